"""The compiled kernels against the numpy versions they replaced, in one run.

    python benchmarks/kernels.py [--repeats 5] [--scales 10,5 50,25]

"before" swaps the numpy versions kept in tests/oracles.py (``pack_v2``, ``plan_v2``, the
decoders' ``*_v1``, ``markov_step_v1``, the env's step by the mapping then ``decode``) back
into core; "after" is the code as it is.
Each cell alternates before and after ``--repeats`` times on the same states and reports the
medians: the greedy's decision at batch 1 and in a batch, the ``pack`` mapping's (random
virtual actions), and the vector env's slots/s (64 envs, random virtual actions of the
paper's mapping, as benchmarks/env_throughput.py).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import oracles  # noqa: E402

from core import access, mapping, packing, policies  # noqa: E402
from core import env as env_module  # noqa: E402
from core.plant import CostTable  # noqa: E402
from core.channel import MarkovChannels  # noqa: E402
from core.env import RemoteEstimationVectorEnv  # noqa: E402
from core.mapping import to_allocation, virtual_dim  # noqa: E402
from core.policies import make_policy  # noqa: E402
from core.spec import generate  # noqa: E402

BATCH = {(10, 5): 256, (50, 25): 32}
NUM_ENVS = 64


#: (module or class, attribute, numpy version): what "before" swaps back in.
NUMPY_VERSIONS = [
    (packing, "pack", oracles.pack_v2),
    (packing, "irc_sic_decoding", oracles.irc_sic_decoding_v1),
    (access, "irc_sic_decoding", oracles.irc_sic_decoding_v1),
    (packing, "sic_decoding", oracles.sic_decoding_v1),
    (access, "sic_decoding", oracles.sic_decoding_v1),
    (access.Decoding, "failure", oracles.failure_v1),
    (access, "sample_delivery", oracles.sample_delivery_v1),
    (env_module, "sample_delivery", oracles.sample_delivery_v1),
    (MarkovChannels, "step", oracles.markov_step_v1),
    (MarkovChannels, "advance", oracles.markov_advance_v1),
    (packing, "plan_rows", oracles.plan_rows_v2),
    (mapping, "plan_rows", oracles.plan_rows_v2),
    (policies, "plan_rows", oracles.plan_rows_v2),
    (env_module.Simulator, "step_virtual", oracles.step_virtual_v1),
    (CostTable, "expected_next", oracles.expected_next_v1),
]


@contextlib.contextmanager
def numpy_kernels():
    """core on the numpy versions of tests/oracles.py."""
    saved = [getattr(owner, name) for owner, name, _ in NUMPY_VERSIONS]
    for owner, name, numpy_version in NUMPY_VERSIONS:
        setattr(owner, name, numpy_version)
    try:
        yield
    finally:
        for (owner, name, _), kept in zip(NUMPY_VERSIONS, saved):
            setattr(owner, name, kept)


def seconds(fn, calls: int) -> float:
    start = time.perf_counter()
    for i in range(calls):
        fn(i)
    return (time.perf_counter() - start) / calls


def compare(fn, calls: int, repeats: int) -> tuple[float, float]:
    """Median seconds per call of ``fn(i)``, (before, after), alternating."""
    fn(0)
    with numpy_kernels():
        fn(0)
    before, after = [], []
    for _ in range(repeats):
        with numpy_kernels():
            before.append(seconds(fn, calls))
        after.append(seconds(fn, calls))
    return float(np.median(before)), float(np.median(after))


def cells(n: int, m: int, repeats: int):
    spec = generate(n, m, seed=0)
    radio = spec.radio
    rng = np.random.default_rng(0)
    b = BATCH.get((n, m), 64)
    aoi = rng.integers(1, 30, (b, n))
    csi = spec.gain_levels_array[rng.integers(0, len(spec.gain_levels_array), (b, n, m))]
    one = max(2, 64 // n)  # calls per timing at batch 1
    for scenario in (2, 3):
        greedy = make_policy("greedy", spec, scenario)
        yield (f"greedy S{scenario}", n, m, 1,
               compare(lambda i: greedy(aoi[i % b][None], csi[i % b][None]), one, repeats))
        yield f"greedy S{scenario}", n, m, b, compare(lambda i: greedy(aoi, csi), 1, repeats)
        action = rng.uniform(-1, 1, (b, virtual_dim(scenario, n, m, "pack")))

        def mapped(i, rows):
            return to_allocation(scenario, action[rows], n, m, radio.p_max_w, "pack",
                                 csi=csi[rows], radio=radio)

        yield (f"pack S{scenario}", n, m, 1,
               compare(lambda i: mapped(i, slice(i % b, i % b + 1)), one, repeats))
        yield f"pack S{scenario}", n, m, b, compare(lambda i: mapped(i, slice(None)), 1, repeats)
        env = RemoteEstimationVectorEnv(spec, scenario, NUM_ENVS, episode_length=128, seed=0)
        env.reset()
        actions = rng.uniform(-1, 1, (32, *env.action_space.shape)).astype(np.float32)
        yield (f"env S{scenario}", n, m, NUM_ENVS,
               compare(lambda i: env.step(actions[i % 32]), 8, repeats))


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--scales", nargs="+", default=["10,5", "50,25"])
    args = p.parse_args(argv)
    rows = []
    print(f"{'what':<10} {'(N,M)':>8} {'batch':>6} {'before ms':>10} {'after ms':>9} "
          f"{'after/s':>9} {'speed-up':>9}")
    for scale in args.scales:
        n, m = map(int, scale.split(","))
        for what, n, m, batch, (before, after) in cells(n, m, args.repeats):
            rate = batch / after  # decisions (env: slots) per second
            rows.append(dict(what=what, n=n, m=m, batch=batch, before_ms=before * 1e3,
                             after_ms=after * 1e3, after_per_s=rate, speedup=before / after))
            print(f"{what:<10} {f'({n},{m})':>8} {batch:>6} {before * 1e3:>10.3f} "
                  f"{after * 1e3:>9.3f} {rate:>9,.0f} {before / after:>8.1f}x", flush=True)
    return rows


if __name__ == "__main__":
    main()
