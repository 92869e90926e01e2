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
3. optionally (measured, not shipped: docs/results.md), tune the members jointly,
   ``tune_epochs`` epochs, on the decisions their mean makes: on
   ``tune_states`` states of each pool system (half drawn from the optimum's stationary law,
   half uniformly), the regret (over the optimum, in units of the state's best value) of the
   soft-min over every action of the ensemble's expected value (temperature
   ``tune_temperature``), weighted by ``tune_weight``, beside step 2's squared error (which
   keeps the values in scale): the mapping's argmin is what the cost is made of, and the
   regression alone leaves the small gaps between a state's actions to chance;
4. export one graph: ``exp`` of the members' mean log value after each of the 2^N outcomes (a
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
import sys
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
from core.optimal import CappedMDP, Solution
from core.plant import CostTable
from core.policies import virtual_action_policy
from core.spec import SystemSpec, generate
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
    tune_epochs: int = 0  # of the joint tune on the decisions (0: none)
    tune_states: int = 2048  # states of each pool system it judges
    tune_weight: float = 10.0  # of the decisions' regret beside the squared error
    tune_temperature: float = 0.01  # of the soft-min, in units of the state's best value
    tune_lr: float = 1e-4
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


@dataclass(frozen=True)
class Solved:
    """A pool system's capped MDP, its optimum and the optimum's after-state values ``h``
    (G, T) over its cost, ``E[h*(tau', g') | g]`` at after-state (tau', g)."""

    spec: SystemSpec
    mdp: CappedMDP
    solution: Solution
    h: np.ndarray


def solve(spec, cfg: ValueGeneralistConfig) -> Solved:
    mdp = CappedMDP(spec, cfg.scenario, cfg.aoi_cap, costs=CostTable(spec.plant_matrices()))
    solution = mdp.solve()
    return Solved(spec, mdp, solution, mdp.expect(solution.value[0][None])[0] / solution.cost)


def _inputs(critic: CrossSystemCritic, solved: Solved, g: np.ndarray, t: np.ndarray):
    """(len(g), F) the networks' inputs at after-states (AoI state ``t``, channel state ``g``)."""
    mdp = solved.mdp
    with torch.no_grad():
        return critic.inputs(torch.tensor(mdp.aoi[t], dtype=torch.float32),
                             torch.tensor(mdp.csi[g], dtype=torch.float32),
                             system_constants(solved.spec, mdp.costs))


def optimum_data(critic: CrossSystemCritic, solved: Solved, cfg: ValueGeneralistConfig,
                 seed: int = 0):
    """The networks' inputs (S, F) at the after-states of a solved system and their targets
    ``log(1 + h - min h)`` (S,): every after-state, or ``cfg.rows`` of them drawn without
    replacement from ``seed``."""
    h = solved.h
    target = np.log1p(h - h.min()).reshape(-1)
    rows = np.arange(target.size)
    if 0 < cfg.rows < target.size:
        rows = np.sort(np.random.default_rng(seed).choice(target.size, cfg.rows, replace=False))
    g, t = np.divmod(rows, h.shape[1])
    return _inputs(critic, solved, g, t), torch.tensor(target[rows], dtype=torch.float32)


def decision_data(critic: CrossSystemCritic, solved: Solved, cfg: ValueGeneralistConfig,
                  seed: int = 0) -> dict:
    """What the tune judges on a solved system: ``cfg.tune_states`` states S (half from the
    optimum's stationary law, half uniform, drawn from ``seed``) with, after each outcome O,
    their indices ``state`` (S, 2) (channel state g, AoI state t), the networks' inputs
    ``x`` (S, O, F) and targets ``target`` (S, O) (as
    :func:`optimum_data`'s); every action's outcome law ``law`` (S, A, O); and each action's
    ``regret`` (S, A) over the state's best, in units of ``scale`` (S, 1), the best action's
    expected ``1 + h - min h``."""
    mdp, h = solved.mdp, solved.h
    share = mdp.stationary(mdp.table_law(solved.solution.policy)).reshape(-1)
    rng = np.random.default_rng(seed)
    half = cfg.tune_states // 2
    pick = np.concatenate([rng.choice(share.size, cfg.tune_states - half, p=share),
                           rng.integers(share.size, size=half)])
    g, t = np.divmod(pick, mdp.n_aoi_states)
    after = mdp.after_index()[t]  # (S, O)
    law = mdp.action_laws()[g]  # (S, A, O)
    value = 1.0 + h[g[:, None], after] - h.min()  # (S, O)
    q = np.einsum("sao,so->sa", law, value)
    scale = q.min(1, keepdims=True)
    s, o = after.shape
    x = _inputs(critic, solved, np.repeat(g, o), after.reshape(-1)).reshape(s, o, -1)
    as_tensor = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    return {"state": torch.from_numpy(np.stack([g, t], 1)), "x": x,
            "target": as_tensor(np.log(value)), "law": as_tensor(law),
            "regret": as_tensor((q - scale) / scale), "scale": as_tensor(scale)}


def decision_regret(log_value: torch.Tensor, data: dict, temperature: float) -> torch.Tensor:
    """(S,) expected regret (:func:`decision_data`'s units) of the soft-min, at
    ``temperature``, over every action of the expected ``exp(log_value)`` (S, O); 0 in the
    limit of a zero temperature wherever the argmin is an optimal action."""
    q = torch.einsum("sao,so->sa", data["law"], torch.exp(log_value)) / data["scale"]
    weights = torch.softmax(-(q - q.min(1, keepdim=True).values) / temperature, 1)
    return (weights * data["regret"]).sum(1)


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


def tune(critic: CrossSystemCritic, decisions: list[dict], cfg: ValueGeneralistConfig,
         log=print) -> list[dict]:
    """Tune every member of ``critic`` jointly on ``decisions`` (:func:`decision_data` of each
    pool system): Adam at ``cfg.tune_lr`` on minibatches of one system's states, the mean
    squared error of the members' mean log value plus ``cfg.tune_weight`` times its
    :func:`decision_regret`; each epoch's mean of both."""
    critic.use = list(range(len(critic.nets)))
    opt = torch.optim.Adam(critic.nets.parameters(), cfg.tune_lr)
    rng = np.random.default_rng(cfg.seed)
    epochs = []
    for epoch in range(cfg.tune_epochs):
        order = [(j, part) for j, d in enumerate(decisions)
                 for part in torch.randperm(len(d["x"])).split(cfg.batch // 2)]
        rng.shuffle(order)
        total = np.zeros(2)
        for j, rows in order:
            d = {k: v[rows] for k, v in decisions[j].items()}
            s, o, f = d["x"].shape
            log_value = critic.log_value(d["x"].reshape(s * o, f)).reshape(s, o)
            error = ((log_value - d["target"]) ** 2).mean()
            regret = decision_regret(log_value, d, cfg.tune_temperature).mean()
            opt.zero_grad()
            (error + cfg.tune_weight * regret).backward()
            opt.step()
            total += (error.item(), regret.item())
        epochs.append({"epoch": epoch, "squared_error": total[0] / len(order),
                       "regret": total[1] / len(order)})
        log(json.dumps({"tune": epochs[-1]}))
    return epochs


def learn(cfg: ValueGeneralistConfig, log=print, init: CrossSystemCritic | None = None
          ) -> tuple[CrossSystemCritic, dict]:
    """The critic of the module docstring and its training record; with ``init`` (a critic
    of ``cfg``'s members, :func:`load_members`), its members instead of step 2's fit."""
    check_scenario(cfg.scenario, "value")
    virtual_dim(cfg.scenario, cfg.sensors, cfg.channels, "value")  # the size limits
    if init is not None and not cfg.tune_epochs:
        raise ValueError("init: tunes the members it gives, and tune_epochs is 0")
    start = time.perf_counter()
    solved = [solve(pool_system(cfg, k), cfg) for k in range(cfg.pool)]
    critic = CrossSystemCritic(solved[0].spec, cfg) if init is None else init
    solve_s = time.perf_counter() - start
    log(json.dumps({"pool": cfg.pool, "solve_s": round(solve_s, 1)}))
    record = {"config": asdict(cfg), "solve_s": round(solve_s, 1)}
    if init is None:
        pool = [optimum_data(critic, one, cfg, k) for k, one in enumerate(solved)]
        losses = []
        for i in range(cfg.members):
            losses.append(fit_member(critic.new_member(cfg.seed + i), pool, cfg, cfg.seed + i))
            log(json.dumps({"member": i, "seed": cfg.seed + i, "last_loss": losses[-1],
                            "wall_s": round(time.perf_counter() - start, 1)}))
        record["last_losses"] = losses
    if cfg.tune_epochs:
        decisions = [decision_data(critic, one, cfg, k) for k, one in enumerate(solved)]
        record["tune"] = tune(critic, decisions, cfg, log)
    record["wall_s"] = round(time.perf_counter() - start, 1)
    return critic.eval(), record


def init_record(folder: Path) -> dict:
    """The training record of the exported value generalist in ``folder`` (``ValueError``
    naming ``init`` if it is not one)."""
    card = json.loads((folder / "card.json").read_text())
    if card.get("recipe") != "value-generalist":
        raise ValueError(f"init: {folder} is not a value generalist (recipe "
                         f"{card.get('recipe')!r})")
    return card["training"]


def load_members(graph: Path, cfg: ValueGeneralistConfig) -> CrossSystemCritic:
    """A critic of ``cfg`` whose members are the weights of an exported generalist graph
    (``models/<id>/actor.onnx`` of :func:`export`)."""
    import onnx
    from onnx import numpy_helper
    weights = {w.name: torch.from_numpy(numpy_helper.to_array(w).copy())
               for w in onnx.load(str(graph)).graph.initializer}
    critic = CrossSystemCritic(pool_system(cfg, 0), cfg)
    for i in range(cfg.members):
        net = critic.new_member(cfg.seed + i)
        try:
            net.load_state_dict({k: weights[f"critic.nets.{i}.{k}"] for k in net.state_dict()})
        except (KeyError, RuntimeError) as exc:
            raise ValueError(f"init: {graph} has no member {i} of hidden {cfg.hidden} and "
                             f"{critic.width} inputs ({exc})") from None
    return critic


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
        "training": {"command": "python -m training.value_generalist", **record,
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
    p.add_argument("--init", metavar="FOLDER",
                   help="an exported value generalist whose members to tune (its config, "
                        "then --set; no new fit)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="a ValueGeneralistConfig field (repeatable)")
    return p


def main(argv=None) -> Path:
    args = build_parser().parse_args(argv)
    set_torch_threads(1)
    with user_errors(None):
        base = init_record(Path(args.init)) if args.init else None
        cfg = config_from_sets(ValueGeneralistConfig, args.set,
                               ValueGeneralistConfig(**base["config"]) if base else None)
        flags = {k: getattr(args, k) for k in ("scenario", "sensors", "channels")}
        cfg = replace(cfg, **{k: v for k, v in flags.items() if v is not None})
        init = load_members(Path(args.init) / "actor.onnx", cfg) if args.init else None
        critic, record = learn(cfg, init=init)
        if base:
            record = {"command": " ".join(["python -m training.value_generalist",
                                           *(argv if argv is not None else sys.argv[1:])]),
                      **record, "members_from": base}
        folder = export(critic, cfg, record, args.id, args.models_dir, replace=args.force)
    print(json.dumps({"model": str(folder), "validation": json.loads(
        (folder / "card.json").read_text())["validation"]["mean"]}))
    return folder


if __name__ == "__main__":
    main()
