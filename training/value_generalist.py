"""One after-state critic for every system of a size: ``python -m training.value_generalist``.

The generalist form of the ``value`` mapping's learner (:mod:`training.value`). Where that one
fits one system's simulated returns, this one learns from other systems' exact optimum:

1. draw ``pool`` systems ``generate(N, M, seed=1000 + 17 k + N, gain_levels="transition")``
   (:func:`pool_system`; never a seed 0..999, which evaluations use) and solve each
   (``core.optimal``, AoI capped at ``aoi_cap``): the optimum's value after every after-state
   (AoI tau' up to the cap, every channel state: ``E[h*(tau', g') | g]``), over its cost;
2. fit ``members`` MLPs apart (member i initialised and shuffled from ``seed + i``) to
   ``log(1 + h - min h)`` at every after-state of every pool system (the values span four
   orders of magnitude), on features that carry no system identity: those of
   ``training.actors.SystemFeatures`` with next-slot constants, and ``core.features``'
   ``log_cost``;
3. export one graph: ``exp`` of the members' mean log value after each of the 2^N outcomes (a
   constant shift of a state's values changes no argmin of the mapping).

``models/<id>/actor.onnx`` takes ``aoi``, ``csi`` and the constants
``core.features.constant_names(True, value=True)``, N and M fixed (the network reads N M pair
features), the batch and the number of gain levels symbolic. ``core.bake`` (``python -m
training.export --generalist``, ``POST /v1/models``) makes it the actor of any (N, M) system,
with no training; a system of another size is refused. The card's ``validation`` is the baked
actor's exact cost over the optimum on ``validate`` more draws of the pool's kind::

    python -m training.value_generalist --sensors 2 --channels 1 --id generalist-s2value-n2-m1
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from core import __version__
from core.artifact import KIND, GeneralistCard, open_session, write_model
from core.bake import bake
from core.cli import user_errors
from core.features import TAU_CAP, constant_names, feature_constants
from core.mapping import check_scenario, virtual_dim
from core.optimal import CappedMDP
from core.plant import CostTable
from core.policies import virtual_action_policy
from core.spec import generate
from training.actors import SystemFeatures
from training.common import FORMAT_VERSION, set_torch_threads
from training.value import (after_states, config_from_sets, log_cost_at, outcome_masks,
                            value_net)

NAMES = constant_names(True, value=True)


@dataclass(frozen=True)
class ValueGeneralistConfig:
    """The pool, the critic and its fit."""

    scenario: int = 2
    sensors: int = 2
    channels: int = 1
    pool: int = 128  # training systems (pool_system)
    rows: int = 14400  # after-states of each drawn at random for the fit (0: all of them)
    aoi_cap: int = 30  # the MDP's, and the critic reads min(tau, aoi_cap)
    hidden: int = 256  # two tanh layers
    members: int = 8  # MLPs fitted apart; the graph averages their log values
    epochs: int = 40
    batch: int = 512
    lr: float = 1e-3  # Adam, cosine-decayed over the epochs
    seed: int = 0
    validate: int = 4  # draws after the pool on which the card states the exact ratio


def pool_seed(cfg: ValueGeneralistConfig, k: int) -> int:
    """The ``generate`` seed of the k-th draw of the pool (k >= cfg.pool: held-out draws)."""
    return 1000 + 17 * k + cfg.sensors


def pool_system(cfg: ValueGeneralistConfig, k: int):
    """The k-th draw of the pool (k >= cfg.pool: held-out draws)."""
    return generate(cfg.sensors, cfg.channels, seed=pool_seed(cfg, k), gain_levels="transition")


def system_constants(spec, costs: CostTable | None = None) -> tuple[torch.Tensor, ...]:
    """``spec``'s constants of :data:`NAMES` (``core.features``), the graph's inputs."""
    values = feature_constants(spec, costs)
    return tuple(torch.from_numpy(values[k]) for k in NAMES)


class CrossSystemCritic(nn.Module):
    """``forward(aoi (B, N), csi (B, N, M), constants) -> (B, 2^N)``: the value (in units of
    the optimal cost, up to a constant) after each outcome, outcome ``o`` delivering sensor n
    iff bit n of ``o`` is set; ``constants`` those of :data:`NAMES` (default: the system last
    given to :meth:`set_system`). The mean log value of the members in :attr:`use`."""

    def __init__(self, spec, cfg: ValueGeneralistConfig):
        super().__init__()
        n, m = spec.n_sensors, spec.n_channels
        self.features = SystemFeatures(spec, next_slot=True)
        self.register_buffer("member", outcome_masks(n))
        self.width = n * m * self.features.pair_features + n * (self.features.sensor_features + 1)
        self.hidden, self.aoi_cap = cfg.hidden, cfg.aoi_cap
        self.nets, self.use = nn.ModuleList(), []
        self.set_system(spec)

    def new_member(self, seed: int) -> nn.Module:
        """A network initialised from ``seed``, answering from now on (in :attr:`use`)."""
        torch.manual_seed(seed)
        self.nets.append(value_net(self.width, self.hidden))
        self.use.append(len(self.nets) - 1)
        return self.nets[-1]

    def set_system(self, spec, costs: CostTable | None = None) -> None:
        self.constants = system_constants(spec, costs)

    def inputs(self, tau: torch.Tensor, csi: torch.Tensor, constants=None) -> torch.Tensor:
        """(B, F) what the networks read of after-states ``tau`` (B, N), ``csi`` (B, N, M)
        (no weights: computed once per training system)."""
        constants = self.constants if constants is None else constants
        pair, sensor = self.features(tau, csi, constants[:-1])
        log_cost = log_cost_at(constants[-1], tau, self.aoi_cap)
        return torch.cat([pair.flatten(1), sensor.flatten(1), log_cost / 10], -1)

    def log_value(self, x: torch.Tensor) -> torch.Tensor:
        """(B,) the members' mean output on inputs ``x`` (B, F)."""
        return torch.stack([self.nets[i](x)[:, 0] for i in self.use]).mean(0)

    def forward(self, aoi: torch.Tensor, csi: torch.Tensor, constants=None) -> torch.Tensor:
        b, n = aoi.shape
        after = after_states(aoi, self.member, self.aoi_cap)
        o = after.shape[1]
        x = self.inputs(after.reshape(b * o, n),
                        csi[:, None].expand(-1, o, -1, -1).reshape(b * o, n, -1), constants)
        return torch.exp(self.log_value(x)).reshape(b, o)

    def q(self, aoi, csi) -> np.ndarray:
        """:meth:`forward` on numpy observations of the system last set (float64)."""
        with torch.no_grad():
            out = self(torch.from_numpy(np.asarray(aoi, dtype=np.float32)),
                       torch.from_numpy(np.asarray(csi, dtype=np.float32)))
        return out.numpy().astype(np.float64)


def optimum_data(critic: CrossSystemCritic, spec, cfg: ValueGeneralistConfig, seed: int = 0):
    """The networks' inputs (S, F) at the after-states of ``spec``'s capped MDP and their
    targets ``log(1 + h - min h)`` (S,), h the optimum's after-state value over its cost:
    every after-state, or ``cfg.rows`` of them drawn without replacement from ``seed``."""
    costs = CostTable(spec.plant_matrices())
    mdp = CappedMDP(spec, cfg.scenario, cfg.aoi_cap, costs=costs)
    solution = mdp.solve()
    h = mdp.expect(solution.value[0][None])[0] / solution.cost  # (G, T)
    target = np.log1p(h - h.min()).reshape(-1)
    rows = np.arange(target.size)
    if 0 < cfg.rows < target.size:
        rows = np.sort(np.random.default_rng(seed).choice(target.size, cfg.rows, replace=False))
    g, t = np.divmod(rows, h.shape[1])
    with torch.no_grad():
        x = critic.inputs(torch.tensor(mdp.aoi[t], dtype=torch.float32),
                          torch.tensor(mdp.csi[g], dtype=torch.float32),
                          system_constants(spec, costs))
    return x, torch.tensor(target[rows], dtype=torch.float32)


def fit_member(net: nn.Module, pool: list, cfg: ValueGeneralistConfig, seed: int) -> float:
    """Fit ``net`` to ``pool`` (:func:`optimum_data` of each system): Adam, cosine-decayed,
    on minibatches of one system at a time, shuffled across the pool; the last epoch's mean
    loss."""
    opt = torch.optim.Adam(net.parameters(), cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.epochs)
    rng = np.random.default_rng(seed)
    for _ in range(cfg.epochs):
        order = [(j, part) for j, (x, _) in enumerate(pool)
                 for part in torch.randperm(len(x)).split(cfg.batch)]
        rng.shuffle(order)
        total = 0.0
        for j, rows in order:
            x, target = pool[j]
            loss = ((net(x[rows])[:, 0] - target[rows]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item()
        sched.step()
    return total / len(order)


def learn(cfg: ValueGeneralistConfig, log=print) -> tuple[CrossSystemCritic, dict]:
    """The critic of the module docstring and its training record."""
    check_scenario(cfg.scenario, "value")
    virtual_dim(cfg.scenario, cfg.sensors, cfg.channels, "value")  # the size limits
    start = time.perf_counter()
    draws = [pool_system(cfg, k) for k in range(cfg.pool)]
    critic = CrossSystemCritic(draws[0], cfg)
    pool = [optimum_data(critic, spec, cfg, k) for k, spec in enumerate(draws)]
    solve_s = time.perf_counter() - start
    log(json.dumps({"pool": cfg.pool, "rows": sum(len(x) for x, _ in pool),
                    "solve_s": round(solve_s, 1)}))
    losses = []
    for i in range(cfg.members):
        losses.append(fit_member(critic.new_member(cfg.seed + i), pool, cfg, cfg.seed + i))
        log(json.dumps({"member": i, "seed": cfg.seed + i, "last_loss": losses[-1],
                        "wall_s": round(time.perf_counter() - start, 1)}))
    return critic.eval(), {"config": asdict(cfg), "solve_s": round(solve_s, 1),
                           "last_losses": losses,
                           "wall_s": round(time.perf_counter() - start, 1)}


class GeneralistValueGraph(nn.Module):
    """``critic`` with the constants as named inputs: the exported graph's signature."""

    def __init__(self, critic: CrossSystemCritic):
        super().__init__()
        self.critic = critic

    def forward(self, aoi, csi, log_urgency, gain_norm, radio, next_ok, log_levels, log_cost):
        return self.critic(aoi, csi, (log_urgency, gain_norm, radio, next_ok, log_levels,
                                      log_cost))


def generalist_bytes(critic: CrossSystemCritic) -> bytes:
    """The generalist ONNX graph of ``critic`` (module docstring): batch and gain levels
    symbolic."""
    from training.export import onnx_bytes
    batch = torch.export.Dim("batch", min=1, max=1_000_000)
    levels = torch.export.Dim("levels", min=1, max=10_000)
    n, m = critic.constants[3].shape[:2]  # next_ok (N, M, H)
    example = (torch.ones(3, n), torch.full((3, n, m), 1e-8), *critic.constants)
    shapes = {"aoi": {0: batch}, "csi": {0: batch}, "log_urgency": None, "gain_norm": None,
              "radio": None, "next_ok": {2: levels}, "log_levels": {0: levels}, "log_cost": None}
    return onnx_bytes(GeneralistValueGraph(critic).eval(), example,
                      {k: shapes[k] for k in ("aoi", "csi", *NAMES)})


def exact_ratios(data: bytes, specs, scenario: int, aoi_cap: int) -> list[dict]:
    """The generalist graph ``data`` baked for each of ``specs``: its exact cost through the
    ``value`` mapping over the optimum's, beside the greedy's (``core.optimal``, AoI capped at
    ``aoi_cap``), one record per system."""
    from core.policies import make_policy
    rows = []
    for spec in specs:
        mdp = CappedMDP(spec, scenario, aoi_cap)
        optimum = mdp.solve().cost
        session = open_session(bake(data, spec, scenario, "value"))
        actor = virtual_action_policy(
            lambda aoi, csi, s=session: s.run(["action"], {"aoi": aoi, "csi": csi})[0], spec,
            scenario, "value")
        rows.append({"optimal": optimum, "actor_over_optimal": mdp.evaluate(actor).cost / optimum,
                     "greedy_over_optimal": mdp.evaluate(make_policy(
                         "greedy", spec, scenario, mdp.costs)).cost / optimum})
    return rows


def validation(data: bytes, cfg: ValueGeneralistConfig) -> dict:
    """The card's ``validation``: :func:`exact_ratios` on ``cfg.validate`` draws after the
    pool."""
    ks = range(cfg.pool, cfg.pool + cfg.validate)
    rows = exact_ratios(data, [pool_system(cfg, k) for k in ks], cfg.scenario, cfg.aoi_cap)
    ratios = [r["actor_over_optimal"] for r in rows]
    return {"systems": [{"seed": pool_seed(cfg, k), **r} for k, r in zip(ks, rows)],
            "aoi_cap": cfg.aoi_cap, "generator": "core.spec.generate",
            "gain_levels": "transition",
            "mean": float(np.mean(ratios)) if rows else None,
            "worst": float(np.max(ratios)) if rows else None}


def export(critic: CrossSystemCritic, cfg: ValueGeneralistConfig, record: dict, model_id: str,
           models_dir="models", *, replace: bool = False) -> Path:
    """``models_dir/<model_id>/``: the generalist graph (checked against torch, baked for
    the pool's first system) and its card."""
    from training.export import OPSET, TOLERANCE, check_graph, refuse_existing
    refuse_existing(models_dir, model_id, replace)
    data = generalist_bytes(critic)
    spec = pool_system(cfg, 0)
    critic.set_system(spec)
    max_diff = check_graph(bake(data, spec, cfg.scenario, "value"), critic, spec, relative=True)
    n, m, d = cfg.sensors, cfg.channels, virtual_dim(cfg.scenario, cfg.sensors, cfg.channels,
                                                      "value")
    levels = "H"  # symbolic
    card = GeneralistCard.model_validate({
        "id": model_id, "kind": KIND, "scenario": cfg.scenario, "mapping": "value",
        "policy": "critic", "recipe": "value-generalist",
        "actor": {"structure": "flat after-state critic", "members": cfg.members,
                  "parameters": sum(p.numel() for p in critic.parameters())},
        "inputs": {"aoi": ["batch", n], "csi": ["batch", n, m], "log_urgency": [n, TAU_CAP + 1],
                   "gain_norm": [2], "radio": [3], "next_ok": [n, m, levels],
                   "log_levels": [levels], "log_cost": [n, TAU_CAP + 1]},
        "outputs": {"action": ["batch", d]},
        "training": {**record, "command": "python -m training.value_generalist",
                     "systems": {"sensors": [n, n], "channels": [m, m], "count": cfg.pool,
                                 "seeds": f"1000 + 17 k + {n}, k < {cfg.pool}",
                                 "gain_levels": "transition",
                                 "generator": "core.spec.generate"}},
        "validation": validation(data, cfg),
        "onnx": {"opset": OPSET, "max_rel_diff_vs_torch": max_diff, "tolerance": TOLERANCE,
                 "torch": torch.__version__},
        "version": __version__, "format": FORMAT_VERSION})
    return write_model(models_dir, model_id, data, card.to_json(), replace=replace)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m training.value_generalist", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", type=int, choices=(1, 2, 3), help="default 2")
    p.add_argument("--sensors", type=int, help="N (default 2)")
    p.add_argument("--channels", type=int, help="M (default 1)")
    p.add_argument("--id", required=True, help="the generalist's id in --models-dir")
    p.add_argument("--models-dir", default="models")
    p.add_argument("--force", action="store_true", help="replace an existing model")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="a ValueGeneralistConfig field (repeatable)")
    return p


def main(argv=None) -> Path:
    args = build_parser().parse_args(argv)
    cfg = config_from_sets(ValueGeneralistConfig, args.set)
    flags = {k: getattr(args, k) for k in ("scenario", "sensors", "channels")}
    cfg = replace(cfg, **{k: v for k, v in flags.items() if v is not None})
    set_torch_threads(1)
    with user_errors(None):
        critic, record = learn(cfg)
        folder = export(critic, cfg, record, args.id, args.models_dir, replace=args.force)
    print(json.dumps({"model": str(folder), "validation": json.loads(
        (folder / "card.json").read_text())["validation"]["mean"]}))
    return folder


if __name__ == "__main__":
    main()
