"""Train an allocator: ``python -m training.train --scenario S --sensors N --channels M``.

Examples::

    python -m training.train --scenario 3                 # (10,5), the project's recipe
    python -m training.train --scenario 3 --sensors 10 --channels 5 --out runs/s3-n10-m5
    python -m training.train --scenario 1 --recipe paper  # the paper's: flat MLP, pure PPO
    python -m training.train --scenario 2 --system hard.json --time-budget 20
    python -m training.train --scenario 2 --mapping naive --sensors 10 --channels 5
    python -m training.train --scenario 1 --algo dqn --sensors 6 --channels 3
    python -m training.train ... --out runs/x --resume      # continue a killed run exactly
    python -m training.train --scenario 3 --generalist --sensors 6:50 --channels 2:25

``--generalist`` trains one actor across systems (training.generalist): every update draws a
fresh generated system, N and M from the ``LO:HI`` ranges of ``--sensors`` / ``--channels``,
the sensor-to-channel ratio from ``--scr``, the channel family from ``--families``; the run
folder is ``runs/generalist-sS`` and ``python -m training.export --checkpoint`` ships it as
``models/generalist-sS`` for baking.

Recipes (``training.recipes``): ``ours`` (default) is the structured actor (``actor=pairs``),
an expert start cloned from the greedy (``expert=greedy``), then PPO fine-tuning, with the
``assign`` mapping in Scenario 1 and ``pack`` in Scenarios 2 and 3; ``paper`` is the paper's
flat MLP, paper mappings and pure PPO (Table II with the documented deviations); ``--algo dqn``
is the paper's DQN benchmark. ``--mapping`` and ``--set`` override either.

The run folder gets ``config.json``, ``system.json``, ``metrics.jsonl`` (one record per
update) and ``checkpoint.pt`` (atomic; ``--resume`` continues from it bit for bit).
Any PPOConfig / DQNConfig field can be overridden with ``--set field=value``.
"""

from __future__ import annotations

import argparse
import json
import sys

from core.cli import user_errors
from training import recipes
from training.recipes import Run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m training.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    recipes.add_run_options(p)
    p.add_argument("--generalist", action="store_true",
                   help="train one actor across drawn systems (recipe ours only)")
    p.add_argument("--scr", default="1.5:3", help="--generalist: range of N / M (LO:HI)")
    p.add_argument("--families", default="paper,transition",
                   help="--generalist: channel families, comma-separated")
    p.add_argument("--algo", default="ppo", choices=("ppo", "dqn"))
    p.add_argument("--out", help="run folder (default runs/<id>)")
    p.add_argument("--resume", action="store_true", help="continue from --out/checkpoint.pt")
    p.add_argument("--stop-after", type=int, default=None,
                   help="stop after this many updates (tests: simulate a kill)")
    return p


def main(argv=None) -> dict:
    return run(build_parser().parse_args(argv))


def run(args) -> dict:
    """Train from parsed arguments; bad systems and settings exit with one ``error:`` line."""
    with user_errors(args.system):
        composed = (recipes.generalist_from_args(args) if args.generalist
                    else recipes.from_args(args, args.algo))
        return train_run(composed, args.out, resume=args.resume, stop_after=args.stop_after,
                         time_budget=args.time_budget, progress=not args.no_progress)


def train_run(composed: Run, out=None, *, resume: bool = False, stop_after: int | None = None,
              time_budget: float | None = None, progress: bool = True) -> dict:
    """Train ``composed`` into ``out`` (default ``runs/<id>``, ``time_budget`` in minutes) and
    print its one-line JSON summary."""
    out = composed.out(out)
    budget = None if time_budget is None else 60.0 * time_budget
    result = composed(out, resume=resume, stop_after=stop_after, progress=progress,
                      time_budget_s=budget)
    print(json.dumps({"out": str(out), "update": result["update"],
                      "avg_sum_mse": result["last"].get("avg_sum_mse"),
                      "stopped": result["stopped"], "wall_s": round(result["wall_s"], 2)}))
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
