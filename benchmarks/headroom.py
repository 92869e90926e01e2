"""Headroom at scale: the lookahead teacher (``core.teacher``) against the greedy
on the same random draws, where the exact optimum cannot be computed.

    python benchmarks/headroom.py [--systems 10x5 16x8] [--scenarios 2 3] [--slots 2000]
        [--runs 2] [--seed 0] [--rollouts 8] [--keep 8]

Systems ``generate(N, M, seed=0, gain_levels="transition")``. Every policy runs ``runs``
simulations of ``slots`` slots from simulator seed ``seed`` (common random numbers: the same
channel paths and decoding draws, :mod:`core.env`), stepped in lockstep, so the per-slot
difference teacher - greedy cancels the shared luck. Teachers: ``one-slot`` (no rollouts, the
exact one-slot best over the candidates) and ``rollout`` (one slot of greedy rollouts,
``rollouts`` of them for the ``keep`` best candidates). Each row prints the greedy's and the
teacher's mean cost [95% CI], the paired difference [95% CI] (all by batch means,
:func:`core.evaluate.batch_means_half_width`), their ratio, and the wall seconds per decision
of one run (a call's time over the runs it batches).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from threadpoolctl import threadpool_limits

from core.env import RemoteEstimationVectorEnv, split_observation
from core.evaluate import batch_means_half_width
from core.policies import make_policy
from core.spec import generate
from core.teacher import Teacher


def lockstep_costs(spec, scenario: int, policies: dict, slots: int, seed: int, runs: int):
    """Run every policy of ``policies`` (name -> ``policy(aoi, csi, slot)``) on its own
    simulator, all seeded ``seed`` (so on the same draws), one slot each in turn.

    Returns costs {name: (slots, runs) sum cost of each step's next slot} and seconds
    {name: wall seconds per decision of one run}.
    """
    n, m = spec.n_sensors, spec.n_channels
    envs = {name: RemoteEstimationVectorEnv(spec, scenario, runs, episode_length=None)
            for name in policies}
    obs = {name: env.reset(seed=seed)[0] for name, env in envs.items()}
    costs = {name: np.empty((slots, runs)) for name in policies}
    seconds = dict.fromkeys(policies, 0.0)
    for t in range(slots):
        for name, policy in policies.items():
            aoi, csi = split_observation(obs[name], n, m)
            start = time.perf_counter()
            allocation = policy(aoi, csi, t)
            seconds[name] += time.perf_counter() - start
            obs[name], _, _, _, info = envs[name].step_allocation(allocation)
            costs[name][t] = info["cost"]
    return costs, {name: s / (slots * runs) for name, s in seconds.items()}


def _interval(x) -> str:
    mean, half = float(np.mean(x)), batch_means_half_width(x)
    return f"{mean:.3f} [{mean - half:.3f}, {mean + half:.3f}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", nargs="+", default=["10x5", "16x8"], help="NxM")
    parser.add_argument("--scenarios", nargs="+", type=int, default=[2, 3])
    parser.add_argument("--slots", type=int, default=2000)
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0, help="simulator seed (CRN)")
    parser.add_argument("--rollouts", type=int, default=8)
    parser.add_argument("--keep", type=int, default=8)
    args = parser.parse_args()
    threadpool_limits(1, user_api="blas")  # small matrices: extra BLAS threads only wait
    print(f"{args.slots} slots x {args.runs} runs, simulator seed {args.seed}; rollout teacher: "
          f"1 slot, {args.rollouts} rollouts of the {args.keep} best candidates")
    print("| system | S | teacher | greedy [95% CI] | teacher [95% CI] | teacher - greedy "
          "[95% CI] | teacher / greedy | greedy s/decision | teacher s/decision |")
    print("|---|---|---|---|---|---|---|---|---|")
    for system in args.systems:
        n, m = (int(x) for x in system.split("x"))
        spec = generate(n, m, seed=0, gain_levels="transition")
        for scenario in args.scenarios:
            greedy = make_policy("greedy", spec, scenario)
            teachers = {
                "one-slot": Teacher(spec, scenario, rollout_slots=0, costs=greedy.costs),
                "rollout": Teacher(spec, scenario, rollout_slots=1, rollouts=args.rollouts,
                                   keep=args.keep, costs=greedy.costs),
            }
            costs, seconds = lockstep_costs(spec, scenario, {"greedy": greedy, **teachers},
                                            args.slots, args.seed, args.runs)
            base = costs["greedy"]
            for name in teachers:
                print(f"| `generate({n}, {m}, 0)` | {scenario} | {name} | {_interval(base)} "
                      f"| {_interval(costs[name])} | {_interval(costs[name] - base)} "
                      f"| {costs[name].mean() / base.mean():.4f} | {seconds['greedy']:.4f} "
                      f"| {seconds[name]:.4f} |", flush=True)


if __name__ == "__main__":
    main()
