"""Slots/s of the vector env (64 envs) and of the exact failure-probability kernels.

    python benchmarks/env_throughput.py [--seconds 1.5]

Each cell runs for about ``--seconds`` of wall time (bounded), with random virtual actions
(the hot path of PPO rollouts) on a generated system of each scale.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from core.access import decode
from core.env import RemoteEstimationVectorEnv
from core.spec import generate

SCALES = [(6, 3), (20, 10), (50, 25)]
NUM_ENVS = 64


def rate(fn, seconds: float, per_call: int) -> float:
    fn()  # warm-up
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        fn()
        calls += 1
    return calls * per_call / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.5)
    args = parser.parse_args()
    rows = []
    for n, m in SCALES:
        spec = generate(n, m, seed=0)
        for scenario in (1, 2, 3):
            env = RemoteEstimationVectorEnv(spec, scenario, NUM_ENVS, episode_length=128, seed=0)
            env.reset()
            rng = np.random.default_rng(0)
            actions = rng.uniform(-1, 1, (32, *env.action_space.shape)).astype(np.float32)
            i = iter(range(10**9))
            env_rate = rate(lambda: env.step(actions[next(i) % 32]), args.seconds, NUM_ENVS)
            alloc = env.sim.to_allocation(actions[0])
            gains = env.sim.gains
            kernel = rate(lambda: decode(scenario, gains, alloc, spec.radio).failure(),
                          args.seconds, NUM_ENVS)
            rows.append((f"({n},{m})", scenario, env_rate, kernel))
    print(f"{'scale':>8} {'scenario':>8} {'env slots/s':>12} {'kernel slots/s':>15}")
    for scale, scenario, env_rate, kernel in rows:
        print(f"{scale:>8} {scenario:>8} {env_rate:>12,.0f} {kernel:>15,.0f}")


if __name__ == "__main__":
    main()
