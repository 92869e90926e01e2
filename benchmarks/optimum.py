"""The exact optimum of small systems against the greedy (shared/notes/optimum.md's table),
as measured by ``core.optimal``, beside the notes' independent figures.

    python benchmarks/optimum.py [--quick]   # --quick: the (2,1) rows only (seconds each)

Each row: ``generate(N, M, seed, gain_levels=channels)``, AoI cap K, power levels p_max/2^k,
k < 4; the optimum and the greedy evaluated exactly on the same MDP, one policy-iteration step
from the greedy (the lookahead teacher with a perfect critic, :func:`core.optimal.run`), the
largest relative change when the cap is raised by 10 (:func:`core.optimal.cap_change`), and the
wall times.
"""

from __future__ import annotations

import argparse
import time

from core.optimal import run
from core.spec import generate

#: (N, M, seed, channels, scenario, K, the notes' optimum, the notes' greedy)
ROWS = [
    (2, 1, 0, "paper", 1, 30, 17.767, 17.801),
    (2, 1, 0, "paper", 2, 30, 13.289, 13.289),
    (2, 1, 0, "transition", 1, 30, 19.492, 19.515),
    (2, 1, 0, "transition", 2, 30, 18.693, 18.907),
    (2, 1, 1, "transition", 2, 30, 9.211, 9.343),
    (3, 1, 0, "transition", 2, 20, 28.465, 30.101),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the (2,1) rows only")
    args = parser.parse_args()
    rows = [r for r in ROWS if not (args.quick and r[0] > 2)]
    print("| system | channels | S | K | optimum | greedy | greedy / optimum | notes: optimum "
          "| notes: greedy | lookahead / optimum | cap +10: largest change | optimum s "
          "| greedy s | row s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for n, m, seed, channels, scenario, cap, notes_opt, notes_greedy in rows:
        start = time.perf_counter()
        report = run(generate(n, m, seed, gain_levels=channels), scenario, aoi_cap=cap)
        change = max(report["cap_check"]["relative_change"].values(), key=abs)
        print(f"| `generate({n}, {m}, {seed})` | {channels} | {scenario} | {cap} "
              f"| {report['optimal']:.3f} | {report['greedy']:.3f} | {report['ratio']:.4f} "
              f"| {notes_opt:.3f} | {notes_greedy:.3f} | {report['lookahead_ratio']:.5f} "
              f"| {change:.1e} "
              f"| {report['optimal_seconds']:.1f} | {report['greedy_seconds']:.1f} "
              f"| {time.perf_counter() - start:.0f} |", flush=True)


if __name__ == "__main__":
    main()
