"""The exact optimum of small systems against the greedy (shared/notes/optimum.md's table),
as measured by ``core.optimal``, beside the notes' independent figures.

    python benchmarks/optimum.py [--quick]   # --quick: the (2,1) rows only (seconds each)
    python benchmarks/optimum.py --teacher [--quick]   # the lookahead teachers' table

Each row: ``generate(N, M, seed, gain_levels=channels)``, AoI cap K, power levels p_max/2^k,
k < 4; the optimum and the greedy evaluated exactly on the same MDP, one policy-iteration step
from the greedy (the lookahead teacher with a perfect critic, :func:`core.optimal.run`), the
largest relative change when the cap is raised by 10 (:func:`core.optimal.cap_change`), and the
wall times.

``--teacher``: on small transition systems in Scenario 2, the exact cost (/ optimum) of the
lookahead teachers with infinitely many rollouts: the lookahead over every action with the
greedy's expected cost of the next H slots as the value (:meth:`CappedMDP.horizon_cost`; H = 1
is the exact one-slot best, what the greedy approximates), and with the greedy's relative value
function (H = inf, one policy-iteration step).
"""

from __future__ import annotations

import argparse
import time

from core.optimal import CappedMDP, run
from core.policies import make_policy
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
#: The teacher table's systems: (N, M, seed, K), transition channels, Scenario 2.
TEACHER_ROWS = [(2, 1, seed, 30) for seed in range(5)] + [(3, 1, 0, 20)]
HORIZONS = (1, 2, 4, 8, 16)


def teachers(rows) -> None:
    """Print the teacher table (module docstring)."""
    print("| system | K | greedy | " + " | ".join(f"H = {h}" for h in HORIZONS)
          + " | H = inf | optimum | row s |")
    print("|---|---|---|" + "---|" * len(HORIZONS) + "---|---|---|")
    for n, m, seed, cap in rows:
        start = time.perf_counter()
        spec = generate(n, m, seed, gain_levels="transition")
        mdp = CappedMDP(spec, 2, cap)
        opt = mdp.solve()
        law = mdp.policy_law(make_policy("greedy", spec, 2, mdp.costs))
        greedy = mdp.evaluate(law=law, v0=opt.value)
        values = [mdp.horizon_cost(law, h) for h in HORIZONS] + [greedy.value[0]]
        costs = [mdp.evaluate_table(mdp.improve(v)).cost for v in values]
        print(f"| `generate({n}, {m}, {seed})` | {cap} | {greedy.cost / opt.cost:.4f} | "
              + " | ".join(f"{c / opt.cost:.4f}" for c in costs)
              + f" | {opt.cost:.3f} | {time.perf_counter() - start:.0f} |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the (2,1) rows only")
    parser.add_argument("--teacher", action="store_true", help="the teachers' table instead")
    args = parser.parse_args()
    if args.teacher:
        teachers([r for r in TEACHER_ROWS if not (args.quick and r[0] > 2)])
        return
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
