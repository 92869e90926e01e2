"""The paper's Tables III and IV over a grid of systems, one Ray task per cell.

::

    python -m training.sweep --grid paper                        # local Ray, every CPU
    python -m training.sweep --grid paper --cells n10-m5,n20-m10 --cells paper-s1,baselines-s1
    python -m training.sweep --grid paper --cells n6-m3/dqn-s1,n10-m5/dqn-s1
    python -m training.sweep --grid paper --cells n51-m17 --budget-scale 0.05   # a quick look
    python -m training.sweep --grid hard --address ray://head:10001 --out /shared/results/hard
    python -m training.sweep --grid paper --tables-only          # rewrite the tables and figures

A grid (``training.grid``) is rows (N, M) with one generated system each and, per row, the
columns: the baselines and lower bounds per scenario, our recipe, the paper's recipe and the
DQN where its actions are enumerable (``training.recipes`` composes each learner's run). A
cell is one Ray task that declares one CPU (every learner runs torch on one thread): it trains
in ``OUT/runs/<row>/<column>`` (resumable), exports the actor to ``OUT/models/t3-<row>-<column>``
(``training.grid.cell_model_id``; ``t3hard-`` on the hard grid: never a shipped model's id),
and evaluates it on the grid's slots and seed (common random numbers with the baselines). The
driver writes each finished cell to ``OUT/cells/<row>/<column>.json`` atomically and skips
finished cells on a rerun, so a killed sweep resumes (cells in flight continue from their last
checkpoint). ``--budget-scale s`` multiplies every training budget; such cells are stored
under ``<column>-x<s>`` (their actors too: ``t3-<row>-<column>-x<s>``) and marked in the
tables.

On a cluster (``--address``), the nodes need this package's dependencies installed and
``OUT`` on storage every node sees; the code of this checkout is shipped as the job's
``working_dir``. The tables (``training.tables``): ``OUT/table3.md`` and ``.csv`` (ours beside
the paper's numbers, the baselines, the ratio to the bound), ``OUT/table4.md`` (decision time
per slot: the actor's onnxruntime call and the service's whole decision beside the greedy's),
``OUT/fig5a.png`` and ``OUT/fig5b.png`` (training curves), ``OUT/estimate.md`` (what the rest
would take).
"""

from __future__ import annotations

import argparse
import math
import os
import socket
import sys
import time
from pathlib import Path

from core.cli import user_errors
from training.common import atomic_write_json, read_jsonl
from training.grid import (COLUMN, EPISODE_SLOTS, EVAL_SEED, GRIDS, Column, Grid,
                           cell_model_id, cell_name, cell_overrides, cell_path, full_episodes,
                           grid_cells, row_name, select, system)
from training.tables import fmt, write_tables

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------ one cell (a task)


def run_cell(grid_name: str, row, column: str, scale: float, out: str) -> dict:
    """Train, export and evaluate one cell (or evaluate the baselines); the cell's record."""
    from training.common import set_torch_threads
    set_torch_threads(1)
    grid, col, row = GRIDS[grid_name], COLUMN[column], tuple(row)
    spec = system(grid, row)
    t0 = time.perf_counter()
    record = {"grid": grid_name, "row": list(row), "column": column, "scenario": col.scenario,
              "kind": col.kind, "budget_scale": scale, "host": socket.gethostname()}
    if col.kind == "baselines":
        record.update(_baselines(grid, spec, col.scenario))
    else:
        record.update(_learner(grid_name, spec, row, col, scale, Path(out)))
    record["wall_s"] = round(time.perf_counter() - t0, 1)
    record["finished"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    return record


def _evaluate(grid: Grid, spec, scenario: int, learned=None, mapping: str = "proposed") -> dict:
    from core.policies import BASELINES
    from training.evaluate import evaluate_all
    return evaluate_all(spec, scenario, learned, mapping=mapping, slots=grid.eval_slots,
                        seed=EVAL_SEED, num_envs=grid.eval_envs,
                        baselines=() if learned else BASELINES)


def _baselines(grid: Grid, spec, scenario: int) -> dict:
    report = _evaluate(grid, spec, scenario)
    return {"results": {k: {"mean": v["mean"], "ci95": v["ci95"], "wall_s": v["wall_s"]}
                        for k, v in report["results"].items()},
            "best": report["best_baseline"], "lower_bounds": report["lower_bounds"]}


def _learner(grid_name: str, spec, row, col: Column, scale: float, out: Path) -> dict:
    from training.recipes import compose
    grid = GRIDS[grid_name]
    run_dir = out / "runs" / row_name(row) / cell_name(col.name, scale)
    ckpt = run_dir / "checkpoint.pt"
    overrides = {k: v for k, v in cell_overrides(grid, col).items() if k != "episodes"}
    episodes = max(1, round(full_episodes(grid, row, col) * scale))
    run = compose(col.recipe, col.scenario, spec, mapping=col.mapping, episodes=episodes,
                  **overrides)
    t0 = time.perf_counter()
    result = run(run_dir, resume=ckpt.exists(), progress=False)
    train_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    if col.kind == "dqn":
        from training.dqn import load_dqn_policy
        policy, _ = load_dqn_policy(ckpt)
        mapping, model = "enumerated", None
    else:
        from core.policies import virtual_action_policy
        from training.evaluate import onnx_mean_fn
        from training.export import export
        mapping, model = run.cfg.mapping, cell_model_id(grid_name, row, col.name, scale)
        folder = export(ckpt, out / "models", evaluate=False, model_name=model, replace=True)
        policy = virtual_action_policy(onnx_mean_fn(folder / "actor.onnx"), spec,
                                       col.scenario, mapping)
    report = _evaluate(grid, spec, col.scenario, {"actor": policy}, mapping)
    log = read_jsonl(run_dir / "metrics.jsonl")
    updates = [r for r in log if "update_s" in r]
    return {"recipe": col.recipe, "mapping": mapping,
            "model": model, "episodes": episodes,
            "updates": math.ceil(episodes / run.cfg.num_envs),
            "slots": episodes * EPISODE_SLOTS,
            "mean": report["results"]["actor"]["mean"],
            "ci95": report["results"]["actor"]["ci95"],
            "lower_bounds": report["lower_bounds"],
            "train_s": round(sum(r["update_s"] for r in updates) + max(
                [r.get("bc_s", 0.0) for r in log], default=0.0), 1),
            "train_call_s": round(train_s, 1), "eval_s": round(time.perf_counter() - t0, 1),
            "stopped": result["stopped"]}


# ---------------------------------------------------------------------------- the driver


def sweep(grid_name: str, out, *, cells: list[str] = (), scale: float = 1.0,
          address: str | None = None, cpus: int | None = None, log=print) -> list[dict]:
    """Run the grid's unfinished (selected) cells on Ray; returns the records written now."""
    import ray
    grid, out = GRIDS[grid_name], Path(out).resolve()
    todo = [(row, col) for row, col in select(grid_cells(grid), list(cells))
            if not cell_path(out, row, col.name, scale).exists()]
    log(f"{len(todo)} cells to run ({grid_name} grid, budget scale {scale:g}) -> {out}")
    if not todo:
        return []
    local = address in (None, "local")
    ray.init(address=None if local else address, num_cpus=(cpus or os.cpu_count()) if local
             else None, include_dashboard=False, log_to_driver=False,
             runtime_env=None if local else {"working_dir": str(ROOT), "excludes": [
                 ".venv", ".git", "runs", "results", "models", "*.rrd"]})
    task = ray.remote(num_cpus=1, max_retries=0)(run_cell)
    pending = {task.remote(grid_name, row, col.name, scale, str(out)): (row, col)
               for row, col in todo}
    written = []
    try:
        while pending:
            [ready], _ = ray.wait(list(pending), num_returns=1)
            row, col = pending.pop(ready)
            try:
                record = ray.get(ready)
            except Exception as exc:  # a failed cell is reported and retried on the next run
                log(f"{row_name(row)} {col.name}: FAILED: {exc}")
                continue
            atomic_write_json(cell_path(out, row, col.name, scale), record)
            written.append(record)
            log(f"{row_name(row)} {col.name}: {_summary(record)} ({record['wall_s']:.0f} s)")
    finally:
        ray.shutdown()
    return written


def _summary(record: dict) -> str:
    """One line of a finished cell (means may be the JSON-safe "inf" of a diverged actor)."""
    if record["kind"] == "baselines":
        best = float(record["results"][record["best"]]["mean"])
        return f"best baseline {record['best']} {fmt(best)}"
    return f"{fmt(float(record['mean']))} after {record['episodes']} episodes"


# --------------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m training.sweep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--grid", required=True, choices=sorted(GRIDS))
    p.add_argument("--out", help="results folder (default results/ for the paper grid, "
                                 "results/<grid> otherwise)")
    p.add_argument("--address", default=None,
                   help="Ray cluster: auto or ray://HOST:PORT (default: a local Ray)")
    p.add_argument("--cpus", type=int, default=None, help="local Ray's CPUs (default: all)")
    p.add_argument("--cells", action="append", default=[],
                   help="comma-separated rows (n10-m5), columns (paper-s1) and cells "
                        "(n10-m5/paper-s1); repeatable, each option narrows the selection")
    p.add_argument("--budget-scale", type=float, default=1.0,
                   help="multiply every training budget (quick looks; kept in the results)")
    p.add_argument("--tables-only", action="store_true", help="only rewrite the tables")
    p.add_argument("--no-timing", action="store_true", help="skip Table IV's measurements")
    p.add_argument("--reference", help="another grid's results folder whose cells estimate the "
                                       "columns this grid has not measured (default: results/ "
                                       "for the hard grid, where it has cells)")
    return p


def main(argv=None) -> list[Path]:
    args = build_parser().parse_args(argv)
    with user_errors():
        if not 0 < args.budget_scale <= 1:
            raise ValueError(f"--budget-scale: expected 0 < s <= 1, got {args.budget_scale}")
        if args.cpus is not None and args.cpus < 1:
            raise ValueError(f"--cpus: expected >= 1, got {args.cpus}")
        out = Path(args.out or ("results" if args.grid == "paper" else f"results/{args.grid}"))
        chosen = select(grid_cells(GRIDS[args.grid]), args.cells)  # bad names fail here
        if not args.tables_only:
            sweep(args.grid, out, cells=args.cells, scale=args.budget_scale,
                  address=args.address, cpus=args.cpus)
        reference = Path(args.reference) if args.reference else (
            Path("results") if args.grid == "hard" and Path("results/cells").is_dir() else None)
        written = write_tables(args.grid, out, timing=not args.no_timing, reference=reference)
    for path in written:
        print(path)
    failed = [f"{row_name(r)}/{c.name}" for r, c in chosen
              if not cell_path(out, r, c.name, args.budget_scale).exists()]
    if failed and not args.tables_only:
        raise SystemExit(f"error: {len(failed)} cells failed ({', '.join(failed)}); "
                         "rerun the same command to retry them")
    return written


if __name__ == "__main__":
    main(sys.argv[1:])
