"""One after-state critic for many small systems, learnt from other systems' exact optimum.

The cross-system form of the ``value`` mapping's learner (``training.value``): for each of
``--pool`` training systems ``generate(N, M, seed=1000 + 17 k + N, gain_levels="transition")``
(never an evaluated seed), ``core.optimal`` solves the system and gives the optimum's value
after every after-state (AoI ``tau'`` up to the cap, every channel state: ``E[h*(tau', g') |
g]``, in units of the optimal cost); one critic, a flat MLP (``training.value.value_net``) of
features that carry no system identity (``training.actors.SystemFeatures`` with the next-slot
constants of ``core.features``, and ``log(J_n(tau') / J_n(1))``), is fitted to
``log(1 + h - min h)`` of every after-state of every training system (the values span four
orders of magnitude; the mapping reads ``exp`` of it: a constant shift changes no argmin).
Then the ``value`` mapping over every action with that critic, given each unseen system's
constants only, is evaluated exactly on ``generate(N, M, seed)`` for ``--seeds`` (cost /
optimum), beside the greedy::

    python benchmarks/value_generalist.py                 # (2,1): 32 systems, 40 epochs
    python benchmarks/value_generalist.py --seed 1        # another initialisation and order

Bounded: ``--pool`` solves of the training systems and one exact evaluation per seed; about
15 minutes at (2,1) with the defaults, beside other jobs on the 2 cores.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from core.features import constant_names, feature_constants  # noqa: E402
from core.optimal import CappedMDP  # noqa: E402
from core.plant import CostTable  # noqa: E402
from core.policies import make_policy  # noqa: E402
from core.spec import generate  # noqa: E402
from critic_lookahead import SCENARIO, Lookahead  # noqa: E402
from training.actors import SystemFeatures  # noqa: E402
from training.common import set_torch_threads  # noqa: E402
from training.value import (after_state_tables, after_states, log_cost_at,  # noqa: E402
                            value_net)

NAMES = constant_names(True)


def system_tables(spec, costs: CostTable, aoi_cap: int) -> tuple:
    """What the critic reads of one system (:meth:`CrossSystemCritic.set_system`), computed
    once: its ``core.features`` constants, its ``log_j`` and its outcomes' delivered sets
    (``training.value.after_state_tables``)."""
    values = feature_constants(spec, costs)
    return (tuple(torch.from_numpy(values[k]) for k in NAMES),
            *after_state_tables(costs, spec.n_sensors, aoi_cap))


class CrossSystemCritic(nn.Module):
    """``value(tau (B, N), csi (B, N, M)) -> (B,)`` the log after-state value of the system
    last given to :meth:`set_system` (its tables only: the weights are every system's)."""

    def __init__(self, spec, hidden: int, aoi_cap: int):
        super().__init__()
        self.features = SystemFeatures(spec, next_slot=True)
        n, m = spec.n_sensors, spec.n_channels
        self.net = value_net(n * m * self.features.pair_features
                             + n * (self.features.sensor_features + 1), hidden)
        self.aoi_cap = aoi_cap

    def set_system(self, tables: tuple) -> None:
        """Read the system of ``tables`` (:func:`system_tables`) from now on."""
        self.constants, self.log_j, self.member = tables

    def value(self, tau: torch.Tensor, csi: torch.Tensor) -> torch.Tensor:
        pair, sensor = self.features(tau, csi, self.constants)
        log_j = log_cost_at(self.log_j, tau, self.aoi_cap)
        x = torch.cat([pair.flatten(1), sensor.flatten(1), log_j / 10], -1)
        return self.net(x)[:, 0]

    def q(self, aoi, csi, monotone: bool = False) -> np.ndarray:
        """(B, 2^N) after-state values of observations (the ``value`` mapping's input);
        ``monotone``: each outcome's value raised to the largest of the outcomes that deliver
        at least its sensors (:func:`monotone_values`)."""
        aoi = torch.from_numpy(np.asarray(aoi, dtype=np.float32))
        csi = torch.from_numpy(np.asarray(csi, dtype=np.float32))
        b, n = aoi.shape
        after = after_states(aoi, self.member, self.aoi_cap)
        o = after.shape[1]
        with torch.no_grad():
            z = self.value(after.reshape(b * o, n),
                           csi[:, None].expand(-1, o, -1, -1).reshape(b * o, n, -1))
        value = np.exp(z.numpy().astype(np.float64)).reshape(b, o)
        return monotone_values(value) if monotone else value


def monotone_values(value: np.ndarray) -> np.ndarray:
    """(B, 2^N) after-state values made non-increasing in the delivered set: ``v'(S) = max
    over T >= S of v(T)``, S, T bit masks. The true value has that order (a sensor delivered
    leaves its AoI at 1 instead of tau + 1, and the cost to go grows with every AoI); a critic
    that breaks it can make withholding a delivery look better."""
    out = value.copy()
    n = int(np.log2(value.shape[-1]))
    for bit in range(n):  # superset maxima, one sensor at a time (sum over subsets, with max)
        has = (np.arange(value.shape[-1]) >> bit) & 1 == 1
        out[:, ~has] = np.maximum(out[:, ~has], out[:, has])
    return out


def optimum_data(spec, aoi_cap: int):
    """``spec``'s tables (:func:`system_tables`), the after-states (tau (S, N), csi (S, N, M))
    of its capped MDP and their targets ``log(1 + h - min h)`` (S,), h the optimum's
    after-state value over its cost."""
    costs = CostTable(spec.plant_matrices())
    mdp = CappedMDP(spec, SCENARIO, aoi_cap, costs=costs)
    solution = mdp.solve()
    h = mdp.expect(solution.value[0][None])[0] / solution.cost  # (G, T)
    g, t = np.meshgrid(np.arange(h.shape[0]), np.arange(h.shape[1]), indexing="ij")
    target = np.log1p(h - h.min()).reshape(-1)
    return (system_tables(spec, costs, aoi_cap),
            torch.tensor(mdp.aoi[t.reshape(-1)], dtype=torch.float32),
            torch.tensor(mdp.csi[g.reshape(-1)], dtype=torch.float32),
            torch.tensor(target, dtype=torch.float32))


def train(critic: CrossSystemCritic, pool: list, epochs: int, batch: int, lr: float,
          seed: int) -> float:
    """Adam, cosine-decayed, on minibatches of one system at a time, shuffled across the
    pool; returns the last epoch's mean loss."""
    opt = torch.optim.Adam(critic.parameters(), lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs)
    rng = np.random.default_rng(seed)
    for _ in range(epochs):
        order = [(j, part) for j, (_, tau, _, _) in enumerate(pool)
                 for part in torch.randperm(len(tau)).split(batch)]
        rng.shuffle(order)
        total = 0.0
        for j, rows in order:
            tables, tau, csi, target = pool[j]
            critic.set_system(tables)
            loss = ((critic.value(tau[rows], csi[rows]) - target[rows]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item()
        sched.step()
    return total / len(order)


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sensors", type=int, default=2)
    p.add_argument("--channels", type=int, default=1)
    p.add_argument("--pool", type=int, default=32, help="training systems")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--aoi-cap", type=int, default=30)
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0, help="the critic's initialisation and order")
    args = p.parse_args(argv)
    set_torch_threads(1)
    torch.manual_seed(args.seed)
    n, m, cap = args.sensors, args.channels, args.aoi_cap
    start = time.perf_counter()
    pool = []
    for k in range(args.pool):
        spec = generate(n, m, seed=1000 + 17 * k + n, gain_levels="transition")
        pool.append(optimum_data(spec, cap))
    critic = CrossSystemCritic(spec, args.hidden, cap)
    loss = train(critic, pool, args.epochs, args.batch, args.lr, args.seed)
    print(f"trained on {args.pool} systems in {time.perf_counter() - start:.0f} s, last loss "
          f"{loss:.5f}", file=sys.stderr, flush=True)
    rows = []
    for seed in args.seeds:
        spec = generate(n, m, seed=seed, gain_levels="transition")
        costs = CostTable(spec.plant_matrices())
        mdp = CappedMDP(spec, SCENARIO, cap, costs=costs)
        optimum = mdp.solve().cost
        critic.set_system(system_tables(spec, costs, cap))
        rows.append({"seed": seed,
                     "greedy": mdp.evaluate(make_policy("greedy", spec, SCENARIO, costs)).cost
                     / optimum,
                     "critic": mdp.evaluate(Lookahead(mdp, critic.q, True)).cost / optimum,
                     "monotone": mdp.evaluate(Lookahead(
                         mdp, lambda a, c: critic.q(a, c, monotone=True), True)).cost / optimum})
        print(f"seed {seed}: " + ", ".join(f"{k} {v:.4f}" for k, v in rows[-1].items()
                                          if k != "seed"), file=sys.stderr, flush=True)
    print(f"\n({n},{m}) transition, scenario {SCENARIO}, AoI cap {cap}, cost / optimum (exact); "
          f"one critic from the optimum of {args.pool} other systems, {args.epochs} epochs, "
          f"seed {args.seed}\n")
    print("| policy | " + " | ".join(f"seed {r['seed']}" for r in rows) + " | mean / worst |")
    print("|---|" + "---|" * (len(rows) + 1))
    for key, label in (("greedy", "greedy"), ("critic", "cross-system critic, every action"),
                       ("monotone", "the same, values made monotone in the delivered set")):
        v = [r[key] for r in rows]
        print(f"| {label} | " + " | ".join(f"{x:.4f}" for x in v)
              + f" | {np.mean(v):.4f} / {np.max(v):.4f} |")
    return rows


if __name__ == "__main__":
    main()
