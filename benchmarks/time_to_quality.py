"""Time to quality: minutes from the start of training to a deterministic actor within 1% of
the greedy (the best baseline on the paper's channels), per scenario, at (20,10).

The clock is the run's own log (wall time of a one-thread run, so at least its CPU time): cloning time (``bc_s``) plus the time of every PPO update up
to the first periodic deterministic evaluation at or below 1.01x the greedy's average on the
same evaluation seed and slots (the update-0 evaluation is the expert start). Runs the recipe
``ours`` in a temporary folder, or reads finished run folders with ``--runs``.

    python benchmarks/time_to_quality.py                        # trains S1-S3 at (20,10)
    python benchmarks/time_to_quality.py --runs runs/prod2/s1-n20-m10 runs/prod2/s2-n20-m10
    python benchmarks/time_to_quality.py --sensors 10 --channels 5 --budget 3

Bounded: ``--budget`` minutes per training run (default 6).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.evaluate import evaluate_policy  # noqa: E402
from core.policies import make_policy  # noqa: E402
from core.spec import SystemSpec  # noqa: E402
from training import train as tr  # noqa: E402
from training.common import read_jsonl  # noqa: E402
from training.ppo import EVAL_SEED, PPOConfig  # noqa: E402

TARGET = 1.01


def measure(run: Path) -> dict:
    cfg = PPOConfig.from_dict(json.loads((run / "config.json").read_text()))
    spec = SystemSpec.load(run / "system.json")
    greedy = evaluate_policy(spec, cfg.scenario, make_policy("greedy", spec, cfg.scenario),
                             slots=cfg.selection.eval_slots, seed=EVAL_SEED,
                             num_envs=cfg.selection.eval_envs).mean
    rows = read_jsonl(run / "metrics.jsonl")
    seconds = max([r["bc_s"] for r in rows if "bc_s" in r], default=0.0)
    reached, start = None, None
    for r in rows:
        seconds += r.get("update_s", 0.0) if "avg_sum_mse" in r else 0.0
        if "eval_det_mse" in r:
            start = r["eval_det_mse"] / greedy if start is None else start
            if r["eval_det_mse"] <= TARGET * greedy:
                reached = (r["update"], seconds / 60)
                break
    return {"run": run.name, "scenario": cfg.scenario, "greedy": greedy,
            "start_ratio": start, "reached": reached}


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", nargs="+", help="finished run folders to read instead of training")
    p.add_argument("--sensors", type=int, default=20)
    p.add_argument("--channels", type=int, default=10)
    p.add_argument("--scenarios", nargs="+", type=int, default=[1, 2, 3])
    p.add_argument("--budget", type=float, default=6.0, help="minutes per training run")
    args = p.parse_args(argv)
    rows = []
    if args.runs:
        rows = [measure(Path(r)) for r in args.runs]
    else:
        with tempfile.TemporaryDirectory() as tmp:
            for s in args.scenarios:
                out = Path(tmp) / f"s{s}"
                tr.main(["--scenario", str(s), "--sensors", str(args.sensors), "--channels",
                         str(args.channels), "--time-budget", str(args.budget), "--out", str(out),
                         "--no-progress"])
                rows.append(measure(out))
    print("| run | S | greedy (eval seed) | start / greedy | reached <= 1.01x at update | "
          "minutes |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        upd, minutes = r["reached"] if r["reached"] else ("not reached", float("nan"))
        print(f"| {r['run']} | {r['scenario']} | {r['greedy']:.3f} | {r['start_ratio']:.4f} | "
              f"{upd} | {minutes:.2f} |")
    return rows


if __name__ == "__main__":
    main()
