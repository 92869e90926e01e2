"""What closes the greedy's last gap on small systems: a value over the `choice` candidates.

The ``choice`` mapping keeps, of the greedy's plan and the greedy's packing with each sensor
visited first (``core.mapping.visit_first_plans``), the one of least expected next-slot cost:
with N <= ``CHOICES`` sensors it is its teacher whatever the learner says (1.0090x the optimum
at (2,1)). This benchmark keeps the same candidates and replaces the next slot's cost by a
value of the state the candidate leads to, ``argmin_A E[V(s') | s, A]``, and evaluates the
resulting policy exactly (``core.optimal``, Scenario 2, transition channels, cost /
optimum). ``--every-action`` judges every action of the optimum's action set instead: the
``value`` mapping (``core.mapping.map_value``). The values:

- ``h*``: the optimum's own relative value (the limit of the candidates);
- ``h greedy``: the greedy's exact relative value, one policy-iteration step from it;
- ``additive``: that value fitted (least squares) by a sum of per-sensor tables over the
  sensor's AoI and its own channel levels;
- ``critic``: an MLP of the state (log-cost of each AoI, each pair's gain level one-hot)
  learned from simulated slots of the greedy (``core.env.Simulator``, 64 rows seeded from
  the system's seed), Monte-Carlo then n-step TD targets of the differential cost in units of
  the mean cost; the lookahead takes its expectation over the next channel levels exactly;
- ``after-state critic``: the same learning on after-states (the AoI after the slot's outcome,
  the gains the decision saw), the lookahead ``sum_o P(o | A) V(tau'(o), g)``: the form a
  mapping evaluates at decision time (``2^N`` values a state), ``training.value``'s learner
  (``--iterations`` its rounds).

Bounded: ``--seeds`` systems, ``ValueConfig.slots`` x ``envs`` simulated slots each (a
few minutes a (2,1) system; ``--sensors 3 --aoi-cap 20 --no-additive`` is tens of minutes a
seed).

    python benchmarks/critic_lookahead.py                  # (2,1), seeds 0-4
    python benchmarks/critic_lookahead.py --seeds 2 --no-after-state
    python benchmarks/critic_lookahead.py --every-action --iterations 2   # the value mapping
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.mapping import Allocation, to_allocation, visit_first_plans  # noqa: E402
from core.optimal import CappedMDP  # noqa: E402
from core.plant import CostTable  # noqa: E402
from core.policies import make_policy  # noqa: E402
from core.spec import generate  # noqa: E402
from core.teacher import ChoiceTeacher  # noqa: E402
from training.common import set_torch_threads  # noqa: E402
from training.value import ValueConfig, fit_differential, learn, simulate, value_net  # noqa: E402

SCENARIO = 2


def features(costs: CostTable, aoi, levels, n_levels: int, aoi_cap: int) -> np.ndarray:
    """(B, N + N M H) float32: log(J_n(min(tau_n, K)) / J_n(1)), then each (sensor, channel)
    pair's level one-hot; ``aoi`` (B, N), ``levels`` (B, N, M) level indices."""
    log_j = costs.log_cost(np.clip(aoi, 1, aoi_cap)) - np.log(costs.table[:, 1])
    return np.concatenate([log_j, np.eye(n_levels)[levels].reshape(len(aoi), -1)],
                          -1).astype(np.float32)


class Lookahead:
    """The policy ``argmin_A sum_o P(o | s, A) q(aoi, csi)[o]`` over the ``choice``
    candidates of every sensor (ties: the greedy's plan, then the lower sensor), or over every
    action (``every_action``: the ``value`` mapping itself), ``q(aoi, csi) -> (B, 2^N)`` the
    value after each outcome; decoding laws from ``mdp`` (exact)."""

    def __init__(self, mdp: CappedMDP, q, every_action: bool = False):
        self.mdp, self.q, self.every_action = mdp, q, every_action

    def __call__(self, aoi, csi, slot=0) -> Allocation:
        mdp = self.mdp
        if self.every_action:
            return to_allocation(SCENARIO, self.q(aoi, csi), mdp.n_sensors, mdp.n_channels,
                                 mdp.spec.radio.p_max_w, "value", csi=csi, radio=mdp.spec.radio)
        b, n = aoi.shape
        every = np.broadcast_to(np.arange(-1, n), (b, n + 1))
        channel, power, _, _ = visit_first_plans(SCENARIO, aoi, csi, mdp.spec.radio,
                                                 mdp.costs, every)
        g, _ = mdp.state_index(aoi, csi)
        law = mdp.outcome_law(np.repeat(mdp.gains[g], n + 1, axis=0),
                              Allocation(channel, power)).reshape(b, n + 1, -1)
        pick = np.arange(b) * (n + 1) + np.einsum("bco,bo->bc", law, self.q(aoi, csi)
                                                  ).argmin(1)
        return Allocation(channel[pick], power[pick])


def level_grid(mdp: CappedMDP, g) -> np.ndarray:
    """(B, N, M) level indices of channel states ``g`` (B,)."""
    n, m = mdp.n_sensors, mdp.n_channels
    return np.stack(np.unravel_index(g, (mdp.n_levels,) * (n * m)), -1).reshape(-1, n, m)


def additive_fit(mdp: CappedMDP, value: np.ndarray) -> np.ndarray:
    """Least squares of ``value`` (G, T) by ``sum_n v_n(tau_n, sensor n's levels)``."""
    n, m, h, k = mdp.n_sensors, mdp.n_channels, mdp.n_levels, mdp.aoi_cap
    g, t = np.divmod(np.arange(value.size), mdp.n_aoi_states)
    levels = level_grid(mdp, np.arange(mdp.n_channel_states))
    own = np.ravel_multi_index(tuple(np.moveaxis(levels, -1, 0)), (h,) * m)  # (G, N)
    width = k * h**m
    x = np.zeros((value.size, n * width))
    for i in range(n):
        x[np.arange(value.size), i * width + (mdp.aoi[t, i] - 1) * h**m + own[g, i]] = 1.0
    coef, *_ = np.linalg.lstsq(x, value.reshape(-1), rcond=None)
    return (x @ coef).reshape(value.shape)


def state_critic(mdp: CappedMDP, cfg: ValueConfig, seed: int):
    """``q`` of a critic of states (the AoI after a slot with the levels after it) learned
    from the greedy's slots, its expectation over the next levels exact."""
    import torch
    costs, n, m, h = mdp.costs, mdp.n_sensors, mdp.n_channels, mdp.n_levels
    greedy = make_policy("greedy", mdp.spec, SCENARIO, costs)
    after, gains, cost = simulate(mdp.spec, SCENARIO, greedy, cfg, seed)
    seen = np.searchsorted(mdp.spec.gain_levels_array, gains)  # the levels, exactly
    s, e = cost.shape
    # the state after slot t has slot t + 1's levels: the next decision's (the last dropped)
    x = features(costs, after[:-1].reshape(-1, n), seen[1:].reshape(-1, n, m), h,
                 mdp.aoi_cap).reshape(s - 1, e, -1)
    net = value_net(x.shape[-1], cfg.hidden)
    fit_differential(net, torch.from_numpy(x), cost[:-1], cfg, seed)
    levels = np.repeat(level_grid(mdp, np.arange(mdp.n_channel_states)), mdp.n_aoi_states, 0)
    grid = features(costs, np.tile(mdp.aoi, (mdp.n_channel_states, 1)), levels, h, mdp.aoi_cap)
    with torch.no_grad():
        table = cost.mean() * net(torch.from_numpy(grid)).numpy()[:, 0]
    return mdp.after_values(table.reshape(mdp.n_channel_states, mdp.n_aoi_states))


def critic_q(critic):
    """``q`` of ``training.value``'s after-state critic (the ``value`` mapping's learner)."""
    import torch

    def q(aoi, csi):
        with torch.no_grad():
            return critic(torch.from_numpy(np.asarray(aoi, dtype=np.float32)),
                          torch.from_numpy(np.asarray(csi, dtype=np.float32))).numpy()
    return q


def run_seed(n_sensors: int, seed: int, aoi_cap: int, cfg: ValueConfig,
             after_state: bool = True, additive: bool = True, every_action: bool = False,
             state: bool = True) -> dict:
    spec = generate(n_sensors, 1, seed=seed, gain_levels="transition")
    costs = CostTable(spec.plant_matrices())
    mdp = CappedMDP(spec, SCENARIO, aoi_cap, costs=costs)
    start = time.perf_counter()
    optimum = mdp.solve()
    greedy = mdp.evaluate(make_policy("greedy", spec, SCENARIO, costs))
    ratio = {"greedy": greedy.cost / optimum.cost,
             "choice teacher": mdp.evaluate(ChoiceTeacher(spec, SCENARIO, costs)).cost
             / optimum.cost}
    values = {"h*": optimum.value[0], "h greedy": greedy.value[0]}
    if additive:
        values["additive"] = additive_fit(mdp, greedy.value[0])
    for name, value in values.items():
        ratio[name] = (mdp.evaluate(Lookahead(mdp, mdp.after_values(value), every_action)).cost
                       / optimum.cost)
    if state:
        ratio["critic"] = (mdp.evaluate(Lookahead(mdp, state_critic(mdp, cfg, seed),
                                                  every_action)).cost / optimum.cost)
    if after_state:
        def judge(critic):
            cost = mdp.evaluate(Lookahead(mdp, critic_q(critic), every_action)).cost
            return {"ratio": cost / optimum.cost}
        _, history = learn(spec, SCENARIO, replace(cfg, seed=seed, aoi_cap=aoi_cap),
                           log=lambda line: None, judge=judge)
        for r in history:
            ratio[f"after-state critic {r['iteration'] + 1}"] = r["ratio"]
    return {"seed": seed, "optimum": optimum.cost, "ratio": ratio,
            "seconds": time.perf_counter() - start}


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sensors", type=int, default=2)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--aoi-cap", type=int, default=30)
    p.add_argument("--no-after-state", action="store_true")
    p.add_argument("--no-state-critic", action="store_true")
    p.add_argument("--no-additive", action="store_true",
                   help="skip the additive fit (its dense least squares: (3,1) needs --no-additive)")
    p.add_argument("--iterations", type=int, default=1,
                   help="the after-state critic's rounds (training.value.ValueConfig)")
    p.add_argument("--every-action", action="store_true",
                   help="judge every action of the greedy's action set, not the candidates")
    args = p.parse_args(argv)
    set_torch_threads(1)
    cfg = ValueConfig(iterations=args.iterations)
    rows = []
    for seed in args.seeds:
        rows.append(run_seed(args.sensors, seed, args.aoi_cap, cfg, not args.no_after_state,
                             not args.no_additive, args.every_action,
                             not args.no_state_critic))
        print(f"seed {seed}: " + ", ".join(f"{k} {v:.4f}" for k, v in rows[-1]["ratio"].items())
              + f" ({rows[-1]['seconds']:.0f} s)", file=sys.stderr, flush=True)
    names = list(rows[0]["ratio"])
    print(f"\n`generate({args.sensors}, 1, seed)`, transition channels, Scenario 2, AoI cap "
          f"{args.aoi_cap}: cost / optimum, exact\n")
    print("| seed | optimum | " + " | ".join(names) + " |")
    print("|---|---|" + "---|" * len(names))
    for r in rows:
        print(f"| {r['seed']} | {r['optimum']:.3f} | "
              + " | ".join(f"{r['ratio'][k]:.4f}" for k in names) + " |")
    if len(rows) > 1:
        mean = {k: np.mean([r["ratio"][k] for r in rows]) for k in names}
        worst = {k: max(r["ratio"][k] for r in rows) for k in names}
        print("| mean / worst | | " + " | ".join(f"{mean[k]:.4f} / {worst[k]:.4f}"
                                                 for k in names) + " |")
    return rows


if __name__ == "__main__":
    main()
