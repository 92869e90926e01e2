"""The sweep's tables and figures from its finished cells: ``OUT/table3.md`` and ``.csv``
(ours beside the paper's numbers, the baselines, the ratio to the bound), ``OUT/claims.md``
(the paper's claims about them, row by row: held, refuted, a tie, untestable or not run),
``OUT/table4.md`` (decision time per slot: the actor's onnxruntime call and the service's
whole decision beside the greedy's, ``core.timing``), ``OUT/fig5a.png`` and ``OUT/fig5b.png``
(training curves), ``OUT/estimate.md`` (what the rest would take). ``python -m training.sweep
--tables-only`` rewrites them.
"""

from __future__ import annotations

import csv
import io
import json
import math
import sys
from pathlib import Path

from core.files import atomic_write_bytes
from core.timing import decision_times
from training.common import atomic_write_json
from training.grid import (COLUMN, COLUMNS, EPISODE_SLOTS, EVAL_SEED, GRIDS, PAPER_COLUMNS,
                           PAPER_TABLE3, PAPER_TABLE4, SYSTEM_SEED, Grid, cell_name,
                           enumerable, full_episodes, grid_cells, row_name)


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


def _ci(cells: dict, row, column: str) -> tuple[float, float]:
    """The 95% interval of a finished cell's cost (the best baseline's for the baselines)."""
    r = cells[(row, column)]  # a diverged cell's interval is stored as strings ("nan", "inf")
    return tuple(map(float, (r["results"][r["best"]] if r["kind"] == "baselines" else r)["ci95"]))


def fmt(x: float | None) -> str:
    """A table's number: 2 decimals, 3 significant digits from 1e6 (and "-" for none)."""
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
    text = fmt(v) + (f" ({fmt(v / b)}x)" if b and math.isfinite(v) else "")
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
                    texts.append(fmt(_paper(grid, row, name)))
                texts.append(_mark(cells, row, name))
            texts.append(fmt(bound(cells, row, scenario)))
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
            ci = _ci(cells, row, col.name)
            line.update(mean=v, ci95_lo=ci[0], ci95_hi=ci[1],
                        best_baseline=r.get("best"), budget_scale=r["budget_scale"],
                        ratio_to_bound=v / b if b else None, wall_s=r["wall_s"],
                        **{k: r.get(k) for k in ("episodes", "train_s", "eval_s", "model")})
        w.writerow(line)
    return buf.getvalue()


# ------------------------------------------------------------------- the paper's claims


#: A learner whose cost is above this many times its row's lower bound has diverged: its 95%
#: interval, from the evaluation's few runs, then says nothing (it spans decades).
DIVERGED = 100.0


def _claim(cells: dict, row, pairs) -> str:
    """The verdict on ``row`` that each pair of (better, worse) columns costs less in its
    first: "held" (every pair's 95% intervals apart in that order, or only the worse one
    diverged), "refuted" (some pair's apart the other way, or only the better one diverged),
    "untestable" (some pair both diverged), else "tie"; the cost ratios after it; "not run"
    naming the first missing cell. A cell trained on part of its budget marks the verdict with
    its scale."""
    missing = [c for pair in pairs for c in pair if (row, c) not in cells]
    if missing:
        return f"not run ({missing[0]})"
    ratios, order = [], []
    for a, b in pairs:
        va, vb = _value(cells, row, a), _value(cells, row, b)
        gone_a, gone_b = (not v <= DIVERGED * bound(cells, row, COLUMN[c].scenario)
                          for v, c in ((va, a), (vb, b)))  # NaN and inf are gone too
        ratios.append(va / vb if math.isfinite(va) and math.isfinite(vb) else math.nan)
        (a_lo, a_hi), (b_lo, b_hi) = _ci(cells, row, a), _ci(cells, row, b)
        order.append("untestable" if gone_a and gone_b else "held" if gone_b
                     else "refuted" if gone_a else "held" if a_hi < b_lo
                     else "refuted" if b_hi < a_lo else "tie")
    verdict = next((v for v in ("refuted", "untestable", "tie") if v in order), "held")
    shown = ", ".join("diverged" if math.isnan(x) else f"{x:.2f}x" if 0.01 <= x < 100
                      else f"{x:.3g}x" for x in ratios)
    scales = {cells[(row, c)]["budget_scale"] for pair in pairs for c in pair} - {1}
    return f"{verdict} ({shown})" + (f" [budget x{min(scales):g}]" if scales else "")


def _best(cells: dict, row, scenario: int) -> str | None:
    """The column of ``row`` with the lowest cost in ``scenario`` (learners and baselines)."""
    found = [(v, c.name) for c in COLUMNS if c.scenario == scenario
             for v in [_value(cells, row, c.name)] if v is not None and math.isfinite(v)]
    return min(found)[1] if found else None


#: The paper's claims about Table III that its cells can test (section VI), in its words.
CLAIMS = (
    ("the proposed S2 mapping beats the naive one (\"25% average reduction\")",
     lambda cells, row: _claim(cells, row, [("paper-s2", "s2naive")])),
    ("S3 < S2 < S1 with the paper's recipe (\"S3 outperforms S2, which performs better than "
     "S1\")", lambda cells, row: _claim(cells, row, [("paper-s3", "paper-s2"),
                                                       ("paper-s2", "paper-s1")])),
    ("S3 < S2 with the best policy of each, learner or baseline (\"gains ... increase "
     "significantly with the scale\", \"50%\" at (51,17))",
     lambda cells, row: _claim(cells, row, [(_best(cells, row, 3) or "paper-s3",
                                             _best(cells, row, 2) or "paper-s2")])),
)


def claims_markdown(grid: Grid, cells: dict) -> str:
    """Each claim of :data:`CLAIMS` row by row (:func:`_claim`'s verdicts, with the cost
    ratios), then how many rows hold it."""
    head = ["(N, M, SCR)", *(f"{i + 1}" for i in range(len(CLAIMS)))]
    lines = [f"{i + 1}. {text}" for i, (text, _) in enumerate(CLAIMS)]
    lines += ["", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    verdicts = [[test(cells, row) for _, test in CLAIMS] for row in grid.rows]
    for row, texts in zip(grid.rows, verdicts):
        lines.append(f"| ({row[0]}, {row[1]}, {row[0] / row[1]:g}) | " + " | ".join(texts)
                     + " |")
    counts = []
    for i in range(len(CLAIMS)):
        words = [v[i].split()[0] for v in verdicts]
        counts.append(" / ".join(f"{words.count(w)} {w}" for w in
                                 ("held", "refuted", "tie", "untestable")) +
                      f" / {words.count('not')} not run")
    lines.append("| rows | " + " | ".join(counts) + " |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------ Table IV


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
    """Fig. 5a (every learner of the row where the most trained, the largest of those: the
    paper's (51,17)) and
    Fig. 5b (the paper recipe's Scenario 1 at each SCR: the largest row at full budget, else
    the largest at any); a scaled budget is named in the title or the legend's row."""
    runs = {key: (out / "runs" / row_name(key[0]) / cell_name(key[1], r["budget_scale"]),
                  r["budget_scale"]) for key, r in cells.items() if r["kind"] != "baselines"}
    written = []
    trained = [row for row in grid.rows if any((row, c) in runs for c in COLUMN)]
    if trained:
        row = max(trained, key=lambda r: (sum((r, c) in runs for c in COLUMN), r[0] * r[1]))
        written += _figure([runs[(row, c.name)] for c in COLUMNS if (row, c.name) in runs],
                           out / "fig5a.png", f"Fig. 5a: ({row[0]},{row[1]}), every learner{{}}",
                           " [budget x{}]")
    per_scr: dict = {}  # SCR -> (full budget?, N M, row)
    for row in grid.rows:
        if (row, "paper-s1") in runs:
            rank = (runs[(row, "paper-s1")][1] == 1, row[0] * row[1], row)
            per_scr[row[0] / row[1]] = max(per_scr.get(row[0] / row[1], rank), rank)
    if per_scr:
        written += _figure([runs[(per_scr[s][2], "paper-s1")] for s in sorted(per_scr)],
                           out / "fig5b.png", "Fig. 5b: Scenario 1 (paper recipe) per SCR{}",
                           " (some at budget x{})")
    return written


def _figure(picked: list, path: Path, title: str, scaled: str) -> list[Path]:
    """``[path]``, the curves of the runs ``picked`` ((folder, budget scale) pairs), the
    scaled budgets named by ``scaled`` in ``title``; ``[]`` (the figure left as it is) where
    a run's log is missing: run folders are not committed, so tables rebuilt from a clone's
    ``results/`` keep its figures."""
    from training.plot import plot
    if not all((folder / "metrics.jsonl").exists() for folder, _ in picked):
        print(f"{path}: kept (a run's metrics.jsonl is not in {path.parent / 'runs'})",
              file=sys.stderr)
        return []
    budgets = sorted({s for _, s in picked if s != 1})
    note = scaled.format(", x".join(f"{s:g}" for s in budgets)) if budgets else ""
    return [plot([f for f, _ in picked], path, smooth=20, log=True, title=title.format(note))]


def cell_seconds(grid: Grid, cells: dict,
                 reference: dict | None = None) -> tuple[dict, list[str]]:
    """({(row, column): estimated CPU seconds}, cells without an estimate) of the cells not run
    at full budget, from the measured ones (``reference``: another grid's cells, for the
    columns this one has not measured: the hard grid's from the paper's).

    A cell run at a smaller budget gives its own cost per training slot (its evaluation does
    not scale). Otherwise a column's cost per slot and its evaluation (or a baseline cell)
    come from its largest full-budget row, scaled linearly in N M (the input size: the
    networks' widths and the env step grow about so); not so the DQN, whose output layer
    grows with N!/(N-M)!: it needs a measured cell of its own row."""
    measured: dict = {}  # column -> (row, record) of its largest full-budget row
    for source in (reference or {}, cells):  # this grid's own cells win
        for (row, column), r in sorted(source.items(), key=lambda kv: kv[0][0][0] * kv[0][0][1]):
            if r["budget_scale"] == 1:
                measured[column] = (row, r)
    seconds, unknown = {}, []
    for row, col in grid_cells(grid):
        r = cells.get((row, col.name))
        if r is not None and r["budget_scale"] == 1:
            continue
        slots = full_episodes(grid, row, col) * EPISODE_SLOTS
        if r is not None:
            seconds[row, col.name] = r["train_s"] / r["slots"] * slots + r["eval_s"]
        elif col.name in measured and col.kind != "dqn":
            r0, m0 = measured[col.name]
            size = row[0] * row[1] / (r0[0] * r0[1])
            seconds[row, col.name] = size * (m0["wall_s"] if col.kind == "baselines" else
                                             m0["train_s"] / m0["slots"] * slots + m0["eval_s"])
        else:
            unknown.append(f"{row_name(row)} {col.name}")
    return seconds, unknown


def estimate(grid: Grid, cells: dict, machines=(1, 4, 16), cores: int = 16,
             reference: dict | None = None, reference_name: str = "",
             command: str = "python -m training.sweep --grid GRID") -> str:
    """Markdown: the totals of :func:`cell_seconds`, the wall time on k machines of ``cores`` cores,
    about max(total / (k cores), longest cell) (one CPU per cell), the command that runs the
    rest on a Ray cluster (``command``: the sweep's, without ``--address``) and each cell's
    estimate in hours."""
    seconds, unknown = cell_seconds(grid, cells, reference)
    total, longest = sum(seconds.values()), max(seconds.values(), default=0.0)
    count = len(seconds)
    lines = [f"Cells not run at full budget: {count} estimated, {len(unknown)} without a "
             "measured cell of their column"
             + (f" (here or in {reference_name})." if reference else "."), "",
             f"Estimated CPU time of the {count} estimated cells: {total / 3600:.1f} "
             f"core-hours; the longest cell {longest / 3600:.1f} h.", "",
             f"| machines ({cores} cores each) | wall time |", "|---|---|"]
    for k in machines:
        lines.append(f"| {k} | {max(total / (k * cores), longest) / 3600:.1f} h |")
    lines += ["", "On a Ray cluster (the nodes with this package installed, OUT on storage "
              "every node sees; finished cells are skipped, cells in flight resume from their "
              "checkpoints):", "", "```bash", f"{command} --address ray://HEAD:10001 --out OUT",
              "```"]
    if seconds:
        columns = [c.name for c in COLUMNS if any(col == c.name for _, col in seconds)]
        lines += ["", "Each cell's estimate, core-hours ('-': run at full budget or no "
                  "estimate):", "", "| (N, M) | " + " | ".join(columns) + " |",
                  "|---|" + "---|" * len(columns)]
        for row in grid.rows:
            hours = [seconds.get((row, c)) for c in columns]
            if any(h is not None for h in hours):
                lines.append(f"| ({row[0]}, {row[1]}) | " + " | ".join(
                    "-" if h is None else f"{h / 3600:.2f}" for h in hours) + " |")
    if unknown:
        lines += ["", "No estimate (no measured cell of the column): " + ", ".join(unknown)]
    return "\n".join(lines)


def write_tables(grid_name: str, out, *, timing: bool = True,
                 reference: Path | None = None) -> list[Path]:
    """Table III (md, csv), Table IV, the figures and the estimate from the finished cells
    (``reference``: another grid's results folder, whose cells estimate the columns this grid
    has not measured)."""
    grid, out = GRIDS[grid_name], Path(out)
    cells = load_cells(out)
    ref = load_cells(reference) if reference is not None else None
    header = (f"<!-- python -m training.sweep --grid {grid_name}: {len(cells)} finished cells; "
              f"{grid.channels} channels, generate(N, M, seed={SYSTEM_SEED}), evaluation "
              f"{grid.eval_slots} slots x {grid.eval_envs} runs, seed {EVAL_SEED} -->\n\n")
    files = {out / "table3.md": header + table3_markdown(grid, cells),
             out / "table3.csv": table3_csv(grid, cells),
             out / "claims.md": header + claims_markdown(grid, cells),
             out / "estimate.md": header + estimate(
                 grid, cells, reference=ref,
                 reference_name=f"{reference.name}/" if reference else "",
                 command=f"python -m training.sweep --grid {grid_name}") + "\n"}
    if timing:
        files[out / "table4.md"] = header + table4_markdown(grid, cells,
                                                           timings(cells, out)) + "\n"
    for path, text in files.items():
        atomic_write_bytes(path, text.encode())
    return [*files, *figures(grid, cells, out)]
