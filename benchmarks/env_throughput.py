"""Slots/s of the vector env (64 envs) and of the exact failure-probability kernels.

    python benchmarks/env_throughput.py [--seconds 1.5] [--scales 50x25 10x5]
    python benchmarks/env_throughput.py --baseline /tmp/base   # another checkout, same table
    python benchmarks/env_throughput.py --parts --scales 50x25 # where a step's time goes

Each cell runs for about ``--seconds`` of wall time (bounded), with random virtual actions
(the hot path of PPO rollouts) on a generated system of each scale. ``--baseline DIR`` runs
the same env cell of the checkout in DIR (e.g. ``git worktree add /tmp/base 7e6e823``) in a
second process right after this one's, cell by cell, and prints both rates and their ratio:
on a noisy machine the ratios of one run are what count.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SCALES = [(6, 3), (20, 10), (50, 25)]
NUM_ENVS = 64


def rate(fn, seconds: float, per_call: int) -> float:
    fn()  # warm-up
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        fn()
        calls += 1
    return calls * per_call / (time.perf_counter() - start)


def env_rate(n: int, m: int, scenario: int, seconds: float, kernel: bool = False):
    """Slots/s of ``RemoteEstimationVectorEnv.step`` (and, with ``kernel``, of
    ``decode(...).failure()`` alone) at (n, m), whatever checkout ``core`` is imported from."""
    from core.access import decode
    from core.env import RemoteEstimationVectorEnv
    from core.spec import generate

    spec = generate(n, m, seed=0)
    env = RemoteEstimationVectorEnv(spec, scenario, NUM_ENVS, episode_length=128, seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (32, *env.action_space.shape)).astype(np.float32)
    i = iter(range(10**9))
    env_slots = rate(lambda: env.step(actions[next(i) % 32]), seconds, NUM_ENVS)
    if not kernel:
        return env_slots, None
    alloc = env.sim.to_allocation(actions[0])
    gains = env.sim.gains
    kernel_slots = rate(lambda: decode(scenario, gains, alloc, spec.radio).failure(), seconds,
                        NUM_ENVS)
    return env_slots, kernel_slots


def step_parts(n: int, m: int, scenario: int, steps: int) -> dict:
    """Microseconds per step of 64 envs at (n, m): the whole step, its random draws (every
    chain's channel uniform and every sensor's decoding uniform, as the env draws them), its
    channel step, and the rest (mapping, decoding, delivery, AoI, costs, observation); and
    ``floor``, the slots/s of a step that were its draws and channel step alone."""
    from core.env import RemoteEstimationVectorEnv
    from core.spec import generate

    env = RemoteEstimationVectorEnv(generate(n, m, seed=0), scenario, NUM_ENVS,
                                    episode_length=128, seed=0)
    env.reset()
    sim = env.sim
    actions = np.random.default_rng(0).uniform(-1, 1, (32, *env.action_space.shape))
    actions = actions.astype(np.float32)
    levels, gains = np.empty_like(sim.levels), np.empty(sim.levels.shape)

    def per_step(fn) -> float:
        for k in range(min(steps, 32)):  # warm-up (and a block of draws)
            fn(k)
        start = time.perf_counter()
        for k in range(steps):
            fn(k)
        return (time.perf_counter() - start) / steps * 1e6

    whole = per_step(lambda k: env.step(actions[k % 32]))
    draws = per_step(lambda k: (sim._channel_draws.next(copy=False), sim._decode_draws.next()))
    uniforms = sim._channel_draws.next()
    channel = per_step(lambda k: sim.channels.advance(sim.levels, uniforms, gains, levels))
    return {"step": whole, "draws": draws, "channel": channel,
            "rest": whole - draws - channel, "floor": NUM_ENVS / (draws + channel) * 1e6}


def print_parts(scales, scenarios, seconds: float) -> None:
    print(f"{'scale':>8} {'scenario':>8} {'step us':>8} {'draws us':>9} {'channel us':>11} "
          f"{'rest us':>8} {'slots/s':>9} {'floor slots/s':>14}")
    for scale in scales:
        n, m = (int(x) for x in scale.split("x"))
        for scenario in scenarios:
            probe = step_parts(n, m, scenario, 8)["step"]  # bound each part by --seconds
            steps = int(np.clip(seconds / 3 / (probe * 1e-6), 32, 20000))
            p = step_parts(n, m, scenario, steps)
            print(f"{f'({n},{m})':>8} {scenario:>8} {p['step']:>8.0f} {p['draws']:>9.0f} "
                  f"{p['channel']:>11.0f} {p['rest']:>8.0f} {NUM_ENVS / p['step'] * 1e6:>9,.0f} "
                  f"{p['floor']:>14,.0f}")


def worker(root: str) -> None:
    """Answer ``n m scenario seconds`` lines on stdin with env slots/s, importing core from
    ``root``."""
    sys.path.insert(0, str(Path(root).resolve()))
    for line in sys.stdin:
        n, m, scenario, seconds = line.split()
        print(env_rate(int(n), int(m), int(scenario), float(seconds))[0], flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.5)
    parser.add_argument("--scales", nargs="+", default=[f"{n}x{m}" for n, m in SCALES],
                        help="NxM sizes (default: %(default)s)")
    parser.add_argument("--scenarios", nargs="+", type=int, default=[1, 2, 3])
    parser.add_argument("--baseline", metavar="DIR", help="a second checkout to compare with")
    parser.add_argument("--parts", action="store_true",
                        help="where a step's time goes: draws, channel step, the rest")
    parser.add_argument("--worker", metavar="ROOT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        return worker(args.worker)
    if args.parts:
        return print_parts(args.scales, args.scenarios, args.seconds)
    base = None
    if args.baseline:
        base = subprocess.Popen([sys.executable, __file__, "--worker", args.baseline],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                cwd=args.baseline)
    rows = []
    for scale in args.scales:
        n, m = (int(x) for x in scale.split("x"))
        for scenario in args.scenarios:
            env_slots, kernel = env_rate(n, m, scenario, args.seconds, kernel=True)
            before = None
            if base is not None:
                base.stdin.write(f"{n} {m} {scenario} {args.seconds}\n")
                base.stdin.flush()
                before = float(base.stdout.readline())
            rows.append((f"({n},{m})", scenario, env_slots, kernel, before))
    if base is not None:
        base.stdin.close()
        base.wait()
    head = f"{'scale':>8} {'scenario':>8} {'env slots/s':>12} {'kernel slots/s':>15}"
    print(head + (f" {'baseline env':>13} {'speed-up':>9}" if base is not None else ""))
    for scale, scenario, env_slots, kernel, before in rows:
        line = f"{scale:>8} {scenario:>8} {env_slots:>12,.0f} {kernel:>15,.0f}"
        if before is not None:
            line += f" {before:>13,.0f} {env_slots / before:>8.2f}x"
        print(line)


if __name__ == "__main__":
    main()
