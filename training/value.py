"""The after-state critic of the ``value`` mapping: ``python -m training.value``.

A small system's allocator as a one-step lookahead (``core.mapping.map_value``): the actor
outputs, for a state (AoI, CSI), the value of the state after each outcome of the slot (the
AoI the delivered set leads to, the CSI the decision saw), and the mapping keeps the action of
least expected value over the whole action set, each decoded exactly. What is learned is the
value, not a policy:

1. simulate a policy (first the greedy) on ``envs`` rows for ``slots`` slots
   (``core.env.Simulator``), recording each slot's after-state and cost;
2. fit an MLP of the after-state to its differential cost to go, in units of the mean cost:
   Monte-Carlo sums over ``mc_horizon`` slots, then ``td_rounds`` refits on ``td_steps``-step
   TD targets of the previous fit;
3. ``iterations`` > 1: simulate the lookahead on the fitted critic and fit again (approximate
   policy iteration).

The exported graph keeps the ONNX contract (aoi [B, N], csi [B, N, M] -> action [B, 2^N]): it
builds the 2^N after-states itself. Features: ``log(J_n(min(tau, aoi_cap)) / J_n(1))`` per
sensor and each pair's nearest gain level (in log scale), one-hot. For systems of
at most ``core.mapping.VALUE_MAX_SENSORS`` sensors (``docs/results.md`` measures it against
the exact optimum)::

    python -m training.value --scenario 2 --sensors 3 --channels 1 --gain-levels transition \\
        --id small-s2value-n3-m1 --optimum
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
from core.access import outcome_members
from core.artifact import Card, write_model
from core.cli import user_errors
from core.env import Simulator
from core.features import log_cost_table
from core.mapping import check_scenario, virtual_dim
from core.plant import CostTable
from core.policies import make_policy, virtual_action_policy
from core.spec import SystemSpec, generate
from training.common import FORMAT_VERSION, atomic_write_json, save_checkpoint, set_torch_threads


@dataclass(frozen=True)
class ValueConfig:
    """Hyperparameters of the after-state critic and its data."""

    envs: int = 64  # simulated rows
    slots: int = 4000  # slots simulated per iteration
    hidden: int = 128  # two tanh layers
    aoi_cap: int = 30  # the features read min(tau, aoi_cap)
    mc_horizon: int = 60  # slots of the first fit's Monte-Carlo sums
    td_steps: int = 8  # n of the n-step TD targets of the refits
    td_rounds: int = 6
    epochs: int = 30  # the first fit's; each refit a fifth (at least 3)
    batch: int = 1024
    lr: float = 1e-3
    iterations: int = 1  # > 1: refit on the lookahead's own slots
    seed: int = 0


def value_net(features: int, hidden: int) -> nn.Sequential:
    """features -> (., 1): two tanh layers of ``hidden``."""
    return nn.Sequential(nn.Linear(features, hidden), nn.Tanh(), nn.Linear(hidden, hidden),
                         nn.Tanh(), nn.Linear(hidden, 1))


def after_state_tables(costs: CostTable, n_sensors: int, aoi_cap: int):
    """``log(J_n(tau) / J_n(1))`` for tau = 0..aoi_cap (tau = 0 reads as 1), (N, aoi_cap + 1)
    float32, and the outcomes' delivered sets, (2^N, N) bool (outcome ``o`` delivers sensor n
    iff bit n of ``o`` is set): what an after-state critic builds its after-states from."""
    return torch.from_numpy(log_cost_table(costs, n_sensors, aoi_cap)), outcome_masks(n_sensors)


def outcome_masks(n_sensors: int) -> torch.Tensor:
    """(2^N, N) bool: outcome ``o`` delivers sensor n iff bit n of ``o`` is set
    (``core.access.outcome_members``)."""
    return torch.from_numpy(outcome_members(n_sensors))


def after_states(aoi: torch.Tensor, member: torch.Tensor, aoi_cap: int) -> torch.Tensor:
    """(B, O, N) the AoI after each outcome of observations ``aoi`` (B, N): 1 where outcome
    ``o`` delivers (``member`` (O, N), :func:`after_state_tables`), else tau + 1 up to the
    cap."""
    return torch.where(member, torch.ones_like(aoi[:, None]),
                       (aoi[:, None] + 1).clamp(max=aoi_cap))


def log_cost_at(log_j: torch.Tensor, tau: torch.Tensor, aoi_cap: int) -> torch.Tensor:
    """(..., N) ``log(J_n(min(tau_n, aoi_cap)) / J_n(1))`` of AoI ``tau`` (..., N), from a
    log-cost table ``log_j`` (N, at least aoi_cap + 1): :func:`after_state_tables`' or
    ``core.features``' ``log_cost``."""
    # An integer clamp: a float one of a reshaped input can leave the bounds of the Clip that
    # torch's ONNX exporter writes undefined (a graph onnx.checker refuses).
    index = tau.long().clamp(1, aoi_cap).unsqueeze(-1)
    return log_j.expand(*tau.shape, log_j.shape[-1]).gather(-1, index)[..., 0]


class AfterStateCritic(nn.Module):
    """``forward(aoi (B, N), csi (B, N, M)) -> (B, 2^N)``: the value (cost units) of the state
    after each outcome, outcome ``o`` delivering sensor n iff bit n of ``o`` is set;
    :meth:`value` the same of given after-states."""

    def __init__(self, spec: SystemSpec, costs: CostTable, cfg: ValueConfig):
        super().__init__()
        n, m = spec.n_sensors, spec.n_channels
        log_j, member = after_state_tables(costs, n, cfg.aoi_cap)
        self.register_buffer("log_j", log_j)
        levels = np.log(spec.gain_levels_array)
        self.register_buffer("log_levels", torch.tensor(levels, dtype=torch.float32))
        self.register_buffer("level_index", torch.arange(levels.size))
        self.register_buffer("member", member)
        self.register_buffer("scale", torch.ones(()))  # the mean cost, set by the fit
        self.aoi_cap = cfg.aoi_cap
        self.net = value_net(n + n * m * levels.size, cfg.hidden)

    def features(self, tau: torch.Tensor, csi: torch.Tensor) -> torch.Tensor:
        """(..., F) of after-states: AoI ``tau`` (..., N), gains ``csi`` (..., N, M)."""
        log_j = log_cost_at(self.log_j, tau, self.aoi_cap)
        distance = (csi.clamp_min(1e-30).log().unsqueeze(-1) - self.log_levels).abs()
        level = (distance.argmin(-1, keepdim=True) == self.level_index).float()
        return torch.cat([log_j, level.flatten(-3)], -1)

    def value(self, tau: torch.Tensor, csi: torch.Tensor) -> torch.Tensor:
        return self.scale * self.net(self.features(tau, csi))[..., 0]

    def forward(self, aoi: torch.Tensor, csi: torch.Tensor) -> torch.Tensor:
        after = after_states(aoi, self.member, self.aoi_cap)
        return self.value(after, csi[:, None].expand(-1, after.shape[1], -1, -1))


def simulate(spec: SystemSpec, scenario: int, policy, cfg: ValueConfig, seed: int):
    """``policy`` for ``cfg.slots`` slots on ``cfg.envs`` rows. Returns the AoI after each slot
    (S, E, N), the gains its decision saw (S, E, N, M) and the slot's cost (S, E)."""
    sim = Simulator(spec, scenario, cfg.envs)
    sim.seed(seed)
    sim.reset_rows(np.arange(cfg.envs))
    after, seen, cost = [], [], []
    for t in range(cfg.slots):
        seen.append(sim.gains.copy())
        c, _ = sim.step(policy(sim.aoi, sim.gains, t))
        after.append(sim.aoi.copy())
        cost.append(c)
    return np.array(after), np.array(seen), np.array(cost)


def fit(critic: AfterStateCritic, after, seen, cost, cfg: ValueConfig, seed: int) -> dict:
    """Fit ``critic`` to the differential cost to go from each after-state of the data
    (:func:`simulate`); its scale is the data's mean cost. Returns the fit's record."""
    critic.scale.fill_(float(cost.mean()))
    with torch.no_grad():
        x = critic.features(torch.from_numpy(after).float(), torch.from_numpy(seen).float())
    return fit_differential(critic.net, x, cost, cfg, seed)


def fit_differential(net: nn.Module, x: torch.Tensor, cost: np.ndarray, cfg: ValueConfig,
                     seed: int) -> dict:
    """Fit ``net`` (features -> (., 1)) on ``x`` (S, E, F), the features of the states of
    slots t = 0..S-1 of E rows, to the differential cost from slot t on, ``cost`` (S, E), in
    units of its mean: Monte-Carlo sums over ``mc_horizon`` slots, then ``td_rounds`` refits
    on ``td_steps``-step TD targets of the previous fit (module docstring)."""
    torch.manual_seed(seed)
    s, e = cost.shape
    mean = float(cost.mean())
    cum = np.concatenate([np.zeros((1, e)), np.cumsum((cost - mean) / mean, 0)])
    flat = x.reshape(s * e, -1)
    opt = torch.optim.Adam(net.parameters(), cfg.lr)
    losses = []

    def train(rows: int, target: np.ndarray, epochs: int) -> None:
        xs, ys = flat[:rows * e], torch.from_numpy(target.reshape(-1).astype(np.float32))
        for _ in range(epochs):
            perm, total = torch.randperm(len(xs)), 0.0
            for i in range(0, len(xs), cfg.batch):
                b = perm[i:i + cfg.batch]
                loss = ((net(xs[b])[:, 0] - ys[b]) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
                total += loss.item() * len(b)
        losses.append(total / len(xs))

    h, n = cfg.mc_horizon, cfg.td_steps
    train(s - h, (cum[h:] - cum[:-h])[:s - h], cfg.epochs)
    for _ in range(cfg.td_rounds):
        with torch.no_grad():
            v = net(flat)[:, 0].numpy().reshape(s, e)
        y = cum[n:s] - cum[:s - n] + v[n:]
        train(s - n, y - y.mean(), max(3, cfg.epochs // 5))
    return {"mean_cost": mean, "last_loss": losses[-1]}


def lookahead_policy(critic: AfterStateCritic, spec: SystemSpec, scenario: int):
    """The ``value`` mapping on ``critic`` as a ``core.policies`` policy."""
    def values(aoi, csi):
        with torch.no_grad():
            return critic(torch.from_numpy(aoi), torch.from_numpy(csi)).numpy()
    return virtual_action_policy(values, spec, scenario, "value")


def learn(spec: SystemSpec, scenario: int, cfg: ValueConfig = ValueConfig(),
          log=print, judge=None) -> tuple[AfterStateCritic, list[dict]]:
    """The critic of ``spec`` after ``cfg.iterations`` rounds (module docstring), and a
    record per round, ``judge(critic) -> dict`` (e.g. an exact evaluation) merged in."""
    check_scenario(scenario, "value")
    virtual_dim(scenario, spec.n_sensors, spec.n_channels, "value")  # the size limits
    costs = CostTable(spec.plant_matrices())
    critic = AfterStateCritic(spec, costs, cfg)
    policy, history = make_policy("greedy", spec, scenario, costs), []
    for it in range(cfg.iterations):
        t0 = time.perf_counter()
        data = simulate(spec, scenario, policy, cfg, cfg.seed + it)
        record = {"iteration": it, "simulated_mean_cost": float(data[2].mean()),
                  **fit(critic, *data, cfg, cfg.seed + it), "wall_s": 0.0}
        record["wall_s"] = round(time.perf_counter() - t0, 1)
        if judge is not None:
            record.update(judge(critic.eval()))
        history.append(record)
        log(json.dumps(record))
        policy = lookahead_policy(critic, spec, scenario)
    return critic.eval(), history


def export(critic: AfterStateCritic, spec: SystemSpec, scenario: int, cfg: ValueConfig,
           history: list[dict], model_id: str, models_dir="models", *, evaluate: bool = True,
           optimum: str | None = None, replace: bool = False) -> Path:
    """``models_dir/<model_id>/``: the critic's ONNX graph and its card (the simulated
    evaluation beside the baselines; ``optimum``: the exact optimum, as
    :func:`training.export.export`'s)."""
    from training.export import (OPSET, TOLERANCE, check_graph, evaluation, graph_onnx_bytes,
                                 onnx_optimum, refuse_existing)
    refuse_existing(models_dir, model_id, replace)
    n, m = spec.n_sensors, spec.n_channels
    data = graph_onnx_bytes(critic, n, m)
    max_diff = check_graph(data, critic, spec, scale=float(critic.scale))
    d = virtual_dim(scenario, n, m, "value")
    card = Card(
        id=model_id, scenario=scenario, mapping="value", policy="critic", recipe="value",
        n_sensors=n, n_channels=m, virtual_dim=d,
        inputs={"aoi": ["batch", n], "csi": ["batch", n, m]}, outputs={"action": ["batch", d]},
        system=spec.model_dump(mode="json"),
        training={"config": asdict(cfg), "history": history,
                  "wall_s": round(sum(r["wall_s"] for r in history), 1),
                  "command": "python -m training.value"},
        onnx={"opset": OPSET, "max_diff_vs_torch_in_mean_costs": max_diff,
              "tolerance": TOLERANCE, "torch": torch.__version__},
        version=__version__, format=FORMAT_VERSION)
    if evaluate:
        card.evaluation = evaluation(data, spec, scenario, "value")
    if optimum is not None:
        card.optimum = onnx_optimum(data, spec, scenario, "value", optimum or None)
    return write_model(models_dir, model_id, data, card.to_json(), replace=replace)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m training.value", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", type=int, default=2, choices=(1, 2, 3))
    p.add_argument("--system", help="a system JSON (default: generate from the options below)")
    p.add_argument("--sensors", type=int, default=2)
    p.add_argument("--channels", type=int, default=1)
    p.add_argument("--system-seed", type=int, default=0)
    p.add_argument("--gain-levels", default="transition", choices=("paper", "transition"))
    p.add_argument("--id", required=True, help="the model's id in --models-dir")
    p.add_argument("--models-dir", default="models")
    p.add_argument("--out", help="run folder for the checkpoint (default runs/<id>)")
    p.add_argument("--optimum", nargs="?", const="runs/optimum_cache.json", default=None,
                   metavar="CACHE", help="put the exact optimum on the card (solves cached)")
    p.add_argument("--no-evaluate", action="store_true", help="skip the simulated evaluation")
    p.add_argument("--force", action="store_true", help="replace an existing model")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="a ValueConfig field (repeatable)")
    return p


def config_from_sets(config_cls, pairs: list[str], base=None):
    """``config_cls`` (a flat dataclass of scalars; or ``base``, one of its instances) with
    the ``--set FIELD=VALUE`` options given, each typed by its field's default."""
    fields = {f: type(v) for f, v in asdict(config_cls()).items()}
    given = {}
    for pair in pairs:
        key, _, raw = pair.partition("=")
        if key not in fields:
            raise SystemExit(f"error: --set {key}: not a {config_cls.__name__} field "
                             f"({', '.join(fields)})")
        try:
            given[key] = fields[key](raw)
        except ValueError:
            raise SystemExit(f"error: --set {key}: expected {fields[key].__name__}, got {raw!r}")
    return config_cls(**given) if base is None else replace(base, **given)


def main(argv=None) -> Path:
    args = build_parser().parse_args(argv)
    cfg = config_from_sets(ValueConfig, args.set)
    set_torch_threads(1)
    with user_errors(args.system):
        spec = (SystemSpec.model_validate_json(Path(args.system).read_bytes()) if args.system
                else generate(args.sensors, args.channels, seed=args.system_seed,
                              gain_levels=args.gain_levels))
        critic, history = learn(spec, args.scenario, cfg)
        out = Path(args.out or Path("runs") / args.id)
        out.mkdir(parents=True, exist_ok=True)
        save_checkpoint(out / "critic.pt", {"algo": "value", "state_dict": critic.state_dict(),
                                           "config": asdict(cfg), "scenario": args.scenario,
                                           "system": spec.model_dump(mode="json")})
        atomic_write_json(out / "history.json", history)
        folder = export(critic, spec, args.scenario, cfg, history, args.id, args.models_dir,
                        evaluate=not args.no_evaluate, optimum=args.optimum, replace=args.force)
    print(json.dumps({"model": str(folder), "iterations": len(history)}))
    return folder


if __name__ == "__main__":
    main()
