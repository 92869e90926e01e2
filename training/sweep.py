"""The paper's Tables III and IV over a grid of systems, one Ray task per cell.

::

    python -m training.sweep --grid paper                        # local Ray, every CPU
    python -m training.sweep --grid paper --cells n10-m5,n20-m10 --cells paper-s1,baselines-s1
    python -m training.sweep --grid paper --cells n6-m3/dqn-s1,n10-m5/dqn-s1
    python -m training.sweep --grid paper --cells n51-m17 --budget-scale 0.05   # a quick look
    python -m training.sweep --grid hard --address ray://head:10001 --out /shared/results/hard
    python -m training.sweep --grid paper --tables-only          # rewrite the tables and figures

A grid is rows (N, M) with one generated system each (``core.spec.generate(N, M, seed)``,
paper or ``transition`` channels) and, per row, these columns: every ``core.policies``
baseline and the lower bounds per scenario (``baselines-sS``), our recipe (``ours-sS``),
the paper's recipe (``paper-s1``, ``paper-s2``, ``s2naive``, ``paper-s3``: flat MLP, the
paper's mappings, Table II PPO for the paper's E episodes) and the DQN (``dqn-s1``) where its
N!/(N-M)! actions are enumerable (``training.dqn.MAX_ACTIONS``). A cell is one Ray task that
declares one CPU (every learner runs torch on one thread): it trains in
``OUT/runs/<row>/<column>`` (resumable), exports the actor to ``OUT/models/<id>``, and
evaluates it on the grid's slots and seed (common random numbers with the baselines). The
driver writes each finished cell to ``OUT/cells/<row>/<column>.json`` atomically and skips
finished cells on a rerun, so a killed sweep resumes (cells in flight continue from their last
checkpoint). ``--budget-scale s`` multiplies every training budget; such cells are stored
under ``<column>-x<s>`` and marked in the tables.

On a cluster (``--address``), the nodes need this package's dependencies installed and
``OUT`` on storage every node sees; the code of this checkout is shipped as the job's
``working_dir``. The tables: ``OUT/table3.md`` and ``.csv`` (ours beside the paper's numbers,
the baselines, the ratio to the bound), ``OUT/table4.md`` (decision time per slot: the actor's
onnxruntime call and the service's whole decision beside the greedy's), ``OUT/fig5a.png`` and
``OUT/fig5b.png`` (training curves), ``OUT/estimate.md`` (what the rest would take).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.artifact import ACTOR_FILE, CARD_FILE, Card, open_session
from core.cli import user_errors
from core.decision import Decider
from core.files import atomic_write_bytes
from core.spec import SystemSpec, generate
from training.common import atomic_write_json, is_hard, model_id, paper_episodes, read_jsonl

ROOT = Path(__file__).resolve().parents[1]
SYSTEM_SEED = 0
EVAL_SEED = 12345  # = training.evaluate.DEFAULT_SEED: the cards' evaluation streams
EPISODE_SLOTS = 128  # T of Table II, every learner's episode_length

#: Table III of the paper, (N, M) -> average sum MSE (10,000 slots) per PAPER_COLUMNS.
PAPER_TABLE3 = {
    (6, 3): (46.6243, 44.7455, 39.0462, 38.0663, 45.8611),
    (10, 5): (None, 73.3188, 65.0766, 63.0768, 50.5058),
    (20, 10): (None, 158.4659, 154.9627, 125.4118, 90.5851),
    (30, 15): (None, 269.2111, 297.5236, 218.3914, 134.0544),
    (40, 20): (None, 403.6164, 397.5561, 286.1228, 175.6329),
    (50, 25): (None, 525.6877, 486.9513, 360.9214, 238.1790),
    (10, 4): (None, 83.3288, 78.8600, 77.6075, 64.2634),
    (20, 8): (None, 196.6553, 172.9613, 157.2169, 94.2942),
    (30, 12): (None, 69.2031, 318.8591, 252.8929, 141.1223),
    (40, 16): (None, 568.8016, 404.8909, 345.0570, 178.3883),
    (50, 20): (None, 35.9785, 563.4724, 434.4692, 239.0142),
    (15, 5): (None, 183.0668, 159.5629, 129.8431, 82.3815),
    (24, 8): (None, 304.3899, 275.5904, 230.7575, 111.8687),
    (33, 11): (None, 524.6109, 438.7793, 343.1833, 157.6327),
    (42, 14): (None, 731.5286, 578.4324, 448.6448, 193.3498),
    (51, 17): (None, 1066.5461, 765.4839, 592.1996, 246.8475),
}
PAPER_COLUMNS = ("dqn-s1", "paper-s1", "s2naive", "paper-s2", "paper-s3")
#: Table IV of the paper, (N, M) -> decision time per slot in ms, Scenarios 1-3.
PAPER_TABLE4 = {
    (6, 3): (0.8665, 0.8889, 0.8155), (10, 5): (0.8660, 0.8977, 0.8685),
    (20, 10): (0.9633, 1.0232, 1.1534), (30, 15): (1.0773, 1.2392, 1.7283),
    (40, 20): (1.2935, 1.4748, 1.7087), (50, 25): (1.6462, 1.8995, 2.0258),
    (10, 4): (0.8521, 0.9293, 0.9190), (20, 8): (1.0042, 1.0821, 1.0263),
    (30, 12): (1.1423, 1.2412, 1.3685), (40, 16): (1.3768, 1.4548, 1.7103),
    (50, 20): (1.5651, 1.8333, 2.0271), (15, 5): (0.9099, 0.9721, 0.8769),
    (24, 8): (1.0567, 1.0564, 0.9209), (33, 11): (1.2135, 1.3257, 1.3358),
    (42, 14): (1.4302, 1.5020, 1.4890), (51, 17): (1.5488, 1.9323, 2.1405),
}


@dataclass(frozen=True)
class Column:
    """One learner or the baselines, in one scenario."""
    name: str
    scenario: int
    kind: str  # "baselines" | "ppo" | "dqn"
    recipe: str = "paper"
    mapping: str | None = None  # None: the recipe's


#: In scheduling order: the cheap cells first, so a partial sweep has whole baseline columns.
COLUMNS = (
    Column("baselines-s1", 1, "baselines"), Column("baselines-s2", 2, "baselines"),
    Column("baselines-s3", 3, "baselines"),
    Column("ours-s1", 1, "ppo", "ours"), Column("ours-s2", 2, "ppo", "ours"),
    Column("ours-s3", 3, "ppo", "ours"),
    Column("paper-s1", 1, "ppo"), Column("paper-s2", 2, "ppo"),
    Column("s2naive", 2, "ppo", mapping="naive"), Column("paper-s3", 3, "ppo"),
    Column("dqn-s1", 1, "dqn"),
)
COLUMN = {c.name: c for c in COLUMNS}


@dataclass(frozen=True)
class Grid:
    """Rows (N, M), their channel family, the evaluation, and config overrides per learner
    ("paper", "ours", "dqn") that stand before ``--budget-scale`` (only the smoke grid has any)."""
    rows: tuple[tuple[int, int], ...]
    channels: str = "paper"
    eval_slots: int = 10_000
    eval_envs: int = 4
    overrides: dict = field(default_factory=dict)


GRIDS = {
    "paper": Grid(tuple(PAPER_TABLE3)),
    "hard": Grid(tuple(PAPER_TABLE3), channels="transition"),
    "smoke": Grid(((4, 2),), eval_slots=200, eval_envs=2, overrides={
        "paper": {"episodes": 16, "eval_every": 1, "eval_slots": 50},
        "ours": {"episodes": 16, "eval_every": 1, "eval_slots": 50, "confirm_slots": 100,
                 "bc_envs": 4, "bc_steps": 8, "bc_grad_steps": 10, "critic_warmup": 1},
        "dqn": {"episodes": 16, "learning_starts": 64}}),
}


def row_name(row) -> str:
    return f"n{row[0]}-m{row[1]}"


def cell_name(column: str, scale: float) -> str:
    return column if scale == 1 else f"{column}-x{scale:g}"


def enumerable(row) -> bool:
    from training.dqn import MAX_ACTIONS
    return math.perm(row[0], min(row)) <= MAX_ACTIONS


def grid_cells(grid: Grid) -> list[tuple[tuple[int, int], Column]]:
    """Every (row, column) of ``grid``, row by row, the DQN only where enumerable."""
    return [(row, col) for row in grid.rows for col in COLUMNS
            if col.kind != "dqn" or enumerable(row)]


def select(cells, patterns: list[str]) -> list:
    """Keep the cells every ``--cells`` option names: comma-separated rows (``n10-m5``),
    columns (``paper-s1``) and single cells (``n10-m5/paper-s1``)."""
    known = {row_name(r) for r, _ in cells} | set(COLUMN) | {
        f"{row_name(r)}/{c.name}" for r, c in cells}
    for group in patterns:
        names = {x.strip() for x in group.split(",") if x.strip()}
        unknown = names - known
        if unknown:
            raise ValueError(f"--cells: unknown {sorted(unknown)}; rows are like n10-m5, "
                             f"columns {list(COLUMN)}, cells like n10-m5/paper-s1")
        cells = [(r, c) for r, c in cells if names & {
            row_name(r), c.name, f"{row_name(r)}/{c.name}"}]
    return cells


def system(grid: Grid, row) -> SystemSpec:
    return generate(row[0], row[1], seed=SYSTEM_SEED, gain_levels=grid.channels)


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
        record.update(_learner(grid, spec, row, col, scale, Path(out)))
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


def full_episodes(grid: Grid, row, col: Column) -> int:
    """A learner cell's training episodes at budget scale 1: the grid's override, else 800
    for our recipe (PPO after its expert start), else the paper's E (Table II)."""
    from training.train import OURS_EPISODES
    override = grid.overrides.get("dqn" if col.kind == "dqn" else col.recipe, {})
    if "episodes" in override:
        return override["episodes"]
    return OURS_EPISODES if col.recipe == "ours" else paper_episodes(*row)


def _learner(grid: Grid, spec, row, col: Column, scale: float, out: Path) -> dict:
    run_dir = out / "runs" / row_name(row) / cell_name(col.name, scale)
    ckpt = run_dir / "checkpoint.pt"
    if col.kind == "dqn":
        from training.dqn import DQNConfig as Config, load_dqn_policy, train
        fields = dict(grid.overrides.get("dqn", {}))
    else:
        from training.ppo import PPOConfig as Config, train
        from training.train import recipe_fields
        fields = recipe_fields(col.recipe, col.scenario)
        if col.mapping:
            fields["mapping"] = col.mapping
        fields.update(grid.overrides.get(col.recipe, {}))
    fields.pop("episodes", None)
    episodes = max(1, round(full_episodes(grid, row, col) * scale))
    cfg = Config(scenario=col.scenario, n_sensors=row[0], n_channels=row[1], seed=0,
                 episodes=episodes, **fields)
    t0 = time.perf_counter()
    result = train(cfg, spec, run_dir, resume=ckpt.exists(), progress=False)
    train_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    if col.kind == "dqn":
        policy, _ = load_dqn_policy(ckpt)
        mapping, model = "enumerated", None
    else:
        from core.policies import virtual_action_policy
        from training.evaluate import onnx_mean_fn
        from training.export import export
        mapping = cfg.mapping
        model = cell_name(model_id(col.scenario, row[0], row[1], mapping, col.recipe,
                                   is_hard(spec)), scale)
        folder = export(ckpt, out / "models", evaluate=False, model_name=model, replace=True)
        policy = virtual_action_policy(onnx_mean_fn(folder / "actor.onnx"), spec,
                                       col.scenario, mapping)
    report = _evaluate(grid, spec, col.scenario, {"actor": policy}, mapping)
    log = read_jsonl(run_dir / "metrics.jsonl")
    updates = [r for r in log if "update_s" in r]
    return {"recipe": "dqn" if col.kind == "dqn" else col.recipe, "mapping": mapping,
            "model": model, "episodes": episodes,
            "updates": math.ceil(episodes / cfg.num_envs),
            "slots": episodes * EPISODE_SLOTS,
            "mean": report["results"]["actor"]["mean"],
            "ci95": report["results"]["actor"]["ci95"],
            "lower_bounds": report["lower_bounds"],
            "train_s": round(sum(r["update_s"] for r in updates) + max(
                [r.get("bc_s", 0.0) for r in log], default=0.0), 1),
            "train_call_s": round(train_s, 1), "eval_s": round(time.perf_counter() - t0, 1),
            "stopped": result["stopped"]}


# ---------------------------------------------------------------------------- the driver


def cell_path(out: Path, row, column: str, scale: float) -> Path:
    return out / "cells" / row_name(row) / f"{cell_name(column, scale)}.json"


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
        return f"best baseline {record['best']} {best:.2f}"
    return f"{float(record['mean']):.2f} after {record['episodes']} episodes"


def load_cells(out) -> dict:
    """{(row, column): record} of every finished cell, the largest budget scale of each."""
    found: dict = {}
    for path in sorted(Path(out).glob("cells/*/*.json")):
        r = json.loads(path.read_text())
        key = (tuple(r["row"]), r["column"])
        if key not in found or r["budget_scale"] > found[key]["budget_scale"]:
            found[key] = r
    return found


# ----------------------------------------------------------------------------- Table III


def bound(cells: dict, row, scenario: int) -> float | None:
    """The largest lower bound of ``row`` in ``scenario``, from any finished cell of it."""
    for (r, column), record in cells.items():
        if r == tuple(row) and COLUMN[column].scenario == scenario:
            return max(record["lower_bounds"].values())
    return None


def _value(cells: dict, row, column: str) -> float | None:
    r = cells.get((row, column))
    if r is None:
        return None
    if r["kind"] == "baselines":
        return float(r["results"][r["best"]]["mean"])
    return float(r["mean"])


def _fmt(x: float | None) -> str:
    if x is None:
        return "-"
    return f"{x:.2f}" if abs(x) < 1e6 else f"{x:.3g}"


def _mark(cells: dict, row, column: str) -> str:
    """A cell's table text: value (ratio to the bound), its budget if scaled, or why not."""
    if column == "dqn-s1" and not enumerable(row):
        return "not enumerable"
    r = cells.get((row, column))
    if r is None:
        return "not run"
    v, b = _value(cells, row, column), bound(cells, row, COLUMN[column].scenario)
    text = _fmt(v) + (f" ({_fmt(v / b)}x)" if b and math.isfinite(v) else "")
    if r["kind"] == "baselines":
        text = f"{r['best'].replace('_', ' ')} {text}"
    return text + (f" [budget x{r['budget_scale']:g}]" if r["budget_scale"] != 1 else "")


SCENARIO_TABLES = {
    1: (("dqn-s1", "DQN"), ("paper-s1", "paper recipe"), ("ours-s1", "ours"),
        ("baselines-s1", "best baseline")),
    2: (("s2naive", "naive mapping"), ("paper-s2", "paper recipe"), ("ours-s2", "ours"),
        ("baselines-s2", "best baseline")),
    3: (("paper-s3", "paper recipe"), ("ours-s3", "ours"), ("baselines-s3", "best baseline")),
}


def table3_markdown(grid: Grid, cells: dict) -> str:
    lines = []
    for scenario, columns in SCENARIO_TABLES.items():
        head = ["(N, M, SCR)"]
        for name, label in columns:
            if name in PAPER_COLUMNS:
                head.append(f"{label}: paper")
            head.append(f"{label}: here")
        head.append("lower bound")
        lines += [f"### Scenario {scenario}", "", "| " + " | ".join(head) + " |",
                  "|" + "---|" * len(head)]
        for row in grid.rows:
            texts = [f"({row[0]}, {row[1]}, {row[0] / row[1]:g})"]
            for name, _ in columns:
                if name in PAPER_COLUMNS:
                    texts.append(_fmt(_paper(grid, row, name)))
                texts.append(_mark(cells, row, name))
            texts.append(_fmt(bound(cells, row, scenario)))
            lines.append("| " + " | ".join(texts) + " |")
        lines.append("")
    return "\n".join(lines)


def _paper(grid: Grid, row, column: str) -> float | None:
    """The paper's Table III value of a cell (paper channels only: the paper's were those)."""
    values = PAPER_TABLE3.get(tuple(row))
    if values is None or column not in PAPER_COLUMNS or grid.channels != "paper":
        return None
    return values[PAPER_COLUMNS.index(column)]


CSV_FIELDS = ("n_sensors", "n_channels", "scr", "column", "scenario", "status", "paper",
              "mean", "ci95_lo", "ci95_hi", "best_baseline", "lower_bound", "ratio_to_bound",
              "budget_scale", "episodes", "train_s", "eval_s", "wall_s", "model")


def table3_csv(grid: Grid, cells: dict) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, lineterminator="\n")
    w.writeheader()
    for row, col in grid_cells(grid):
        r = cells.get((row, col.name))
        b = bound(cells, row, col.scenario)
        line = {"n_sensors": row[0], "n_channels": row[1], "scr": f"{row[0] / row[1]:g}",
                "column": col.name, "scenario": col.scenario, "lower_bound": b,
                "status": "not run" if r is None else "done",
                "paper": _paper(grid, row, col.name)}
        if r is not None:
            v = _value(cells, row, col.name)
            ci = (r["results"][r["best"]] if r["kind"] == "baselines" else r)["ci95"]
            line.update(mean=v, ci95_lo=ci[0], ci95_hi=ci[1],
                        best_baseline=r.get("best"), budget_scale=r["budget_scale"],
                        ratio_to_bound=v / b if b else None, wall_s=r["wall_s"],
                        **{k: r.get(k) for k in ("episodes", "train_s", "eval_s", "model")})
        w.writerow(line)
    return buf.getvalue()


# ------------------------------------------------------------------------------ Table IV


def decision_times(folder, states: int = 60, seed: int = 0) -> dict:
    """Median ms per slot (batch 1) of a model folder's onnxruntime call (``onnx``), of the
    service's whole decision with the actor (``actor``: actor, mapping, failure
    probabilities, expected cost: ``core.decision``, as the service decides) and with the
    greedy (``greedy``), on the same random states, interleaved so that load drifts hit all
    alike."""
    folder = Path(folder)
    card = Card.model_validate_json((folder / CARD_FILE).read_bytes())
    spec = SystemSpec.model_validate(card.system)
    model = Decider(open_session(folder / ACTOR_FILE), spec, card.scenario, card.mapping)
    rng = np.random.default_rng(seed)
    n, m, levels = spec.n_sensors, spec.n_channels, spec.gain_levels_array
    aoi = rng.integers(1, 5, (states, 1, n))
    csi = levels[rng.integers(0, levels.size, (states, 1, n, m))]
    model.decide(aoi[0], csi[0], 0, "actor")  # warm the session and the cost table
    times = {"actor": [], "greedy": [], "onnx": []}
    for a, c in zip(aoi, csi):
        for name in ("actor", "greedy"):
            t0 = time.perf_counter()
            model.decide(a, c, 0, name)
            times[name].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        model.actor_action(a, c)
        times["onnx"].append(time.perf_counter() - t0)
    return {k: 1e3 * float(np.median(v)) for k, v in times.items()}


def timings(cells: dict, out: Path, states: int = 60) -> dict:
    """{model id: decision_times} for every exported actor of ``cells``, cached in
    ``OUT/timing.json`` (measured once per model, in the driver, after the sweep's cells)."""
    path = out / "timing.json"
    cache = json.loads(path.read_text()) if path.exists() else {}
    for r in cells.values():
        model = r.get("model")
        if model and model not in cache and (out / "models" / model).is_dir():
            cache[model] = decision_times(out / "models" / model, states)
            atomic_write_json(path, cache)
    return cache


def table4_markdown(grid: Grid, cells: dict, times: dict) -> str:
    head = ["(N, M, SCR)"]
    for s in (1, 2, 3):
        head += [f"S{s} paper", f"S{s} paper recipe: onnx / decision",
                 f"S{s} ours: onnx / decision", f"S{s} greedy decision"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in grid.rows:
        texts = [f"({row[0]}, {row[1]}, {row[0] / row[1]:g})"]
        for s in (1, 2, 3):
            paper = PAPER_TABLE4.get(tuple(row))
            texts.append(f"{paper[s - 1]:.3f}" if paper else "-")
            greedy = "not run"
            for column in (f"paper-s{s}", f"ours-s{s}"):
                t = times.get((cells.get((row, column)) or {}).get("model"))
                texts.append("not run" if t is None else f"{t['onnx']:.3f} / {t['actor']:.3f}")
                greedy = greedy if t is None else f"{t['greedy']:.3f}"
            texts.append(greedy)
        lines.append("| " + " | ".join(texts) + " |")
    return "\n".join(lines)


# ------------------------------------------------------------------- figures and estimate


def figures(grid: Grid, cells: dict, out: Path) -> list[Path]:
    """Fig. 5a (every learner of the largest row that trained, the paper's (51,17)) and
    Fig. 5b (the paper recipe's Scenario 1 at each SCR: the largest row at full budget, else
    the largest at any); a scaled budget is named in the title or the legend's row."""
    from training.plot import plot
    runs = {key: (out / "runs" / row_name(key[0]) / cell_name(key[1], r["budget_scale"]),
                  r["budget_scale"]) for key, r in cells.items() if r["kind"] != "baselines"}
    written = []
    trained = [row for row in grid.rows if any((row, c) in runs for c in COLUMN)]
    if trained:
        row = max(trained, key=lambda r: r[0] * r[1])
        picked = [runs[(row, c.name)] for c in COLUMNS if (row, c.name) in runs]
        budgets = sorted({s for _, s in picked if s != 1})
        note = f" [budget x{', x'.join(f'{s:g}' for s in budgets)}]" if budgets else ""
        written.append(plot([f for f, _ in picked], out / "fig5a.png", smooth=20, log=True,
                            title=f"Fig. 5a: ({row[0]},{row[1]}), every learner{note}"))
    per_scr: dict = {}  # SCR -> (full budget?, N M, row)
    for row in grid.rows:
        if (row, "paper-s1") in runs:
            rank = (runs[(row, "paper-s1")][1] == 1, row[0] * row[1], row)
            per_scr[row[0] / row[1]] = max(per_scr.get(row[0] / row[1], rank), rank)
    if per_scr:
        picked = [runs[(per_scr[s][2], "paper-s1")] for s in sorted(per_scr)]
        budgets = sorted({s for _, s in picked if s != 1})
        note = f" (some at budget x{', x'.join(f'{s:g}' for s in budgets)})" if budgets else ""
        written.append(plot([f for f, _ in picked], out / "fig5b.png", smooth=20, log=True,
                            title=f"Fig. 5b: Scenario 1 (paper recipe) per SCR{note}"))
    return written


def estimate_seconds(grid: Grid, cells: dict) -> tuple[float, float, int, list[str]]:
    """(total CPU seconds, longest cell, cells estimated, cells without an estimate) of the
    cells not run at full budget, from the measured ones.

    A cell run at a smaller budget gives its own cost per training slot (its evaluation does
    not scale). Otherwise a column's cost per slot and its evaluation (or a baseline cell)
    come from its largest full-budget row, scaled linearly in N M (the input size: the
    networks' widths and the env step grow about so); not so the DQN, whose output layer
    grows with N!/(N-M)!: it needs a measured cell of its own row."""
    measured: dict = {}  # column -> (row, record) of its largest full-budget row
    for (row, column), r in sorted(cells.items(), key=lambda kv: kv[0][0][0] * kv[0][0][1]):
        if r["budget_scale"] == 1:
            measured[column] = (row, r)
    total, longest, count, unknown = 0.0, 0.0, 0, []
    for row, col in grid_cells(grid):
        r = cells.get((row, col.name))
        if r is not None and r["budget_scale"] == 1:
            continue
        slots = full_episodes(grid, row, col) * EPISODE_SLOTS
        if r is not None:
            seconds = r["train_s"] / r["slots"] * slots + r["eval_s"]
        elif col.name in measured and col.kind != "dqn":
            r0, m0 = measured[col.name]
            size = row[0] * row[1] / (r0[0] * r0[1])
            seconds = size * (m0["wall_s"] if col.kind == "baselines" else
                              m0["train_s"] / m0["slots"] * slots + m0["eval_s"])
        else:
            unknown.append(f"{row_name(row)} {col.name}")
            continue
        total, longest, count = total + seconds, max(longest, seconds), count + 1
    return total, longest, count, unknown


def estimate(grid: Grid, cells: dict, machines=(1, 4, 16), cores: int = 16) -> str:
    """Markdown: :func:`estimate_seconds` and the wall time on k machines of ``cores`` cores,
    about max(total / (k cores), longest cell) (one CPU per cell)."""
    total, longest, count, unknown = estimate_seconds(grid, cells)
    lines = [f"Cells not run at full budget: {count} estimated, {len(unknown)} without a "
             "measured cell of their column.", "",
             f"Estimated CPU time of the rest: {total / 3600:.1f} core-hours; the longest cell "
             f"{longest / 3600:.1f} h.", "",
             f"| machines ({cores} cores each) | wall time |", "|---|---|"]
    for k in machines:
        lines.append(f"| {k} | {max(total / (k * cores), longest) / 3600:.1f} h |")
    if unknown:
        lines += ["", "No estimate (no measured cell of the column): " + ", ".join(unknown)]
    return "\n".join(lines)


def write_tables(grid_name: str, out, *, timing: bool = True) -> list[Path]:
    """Table III (md, csv), Table IV, the figures and the estimate from the finished cells."""
    grid, out = GRIDS[grid_name], Path(out)
    cells = load_cells(out)
    header = (f"<!-- python -m training.sweep --grid {grid_name}: {len(cells)} finished cells; "
              f"{grid.channels} channels, generate(N, M, seed={SYSTEM_SEED}), evaluation "
              f"{grid.eval_slots} slots x {grid.eval_envs} runs, seed {EVAL_SEED} -->\n\n")
    files = {out / "table3.md": header + table3_markdown(grid, cells),
             out / "table3.csv": table3_csv(grid, cells),
             out / "estimate.md": header + estimate(grid, cells) + "\n"}
    if timing:
        files[out / "table4.md"] = header + table4_markdown(grid, cells,
                                                           timings(cells, out)) + "\n"
    for path, text in files.items():
        atomic_write_bytes(path, text.encode())
    return [*files, *figures(grid, cells, out)]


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
        written = write_tables(args.grid, out, timing=not args.no_timing)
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
