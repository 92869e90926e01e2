"""The paper's grid of systems: rows (N, M), columns (learners and baselines), cells.

A grid is rows (N, M) with one generated system each (``core.spec.generate(N, M, seed)``,
paper or ``transition`` channels) and, per row, these columns: every ``core.policies``
baseline and the lower bounds per scenario (``baselines-sS``), our recipe (``ours-sS``),
the paper's recipe (``paper-s1``, ``paper-s2``, ``s2naive``, ``paper-s3``: flat MLP, the
paper's mappings, Table II PPO for the paper's E episodes) and the DQN (``dqn-s1``) where its
N!/(N-M)! actions are enumerable (``training.dqn.MAX_ACTIONS``); the recipes are
``training.recipes``'. Here too: the paper's Tables III and IV (its numbers, beside ours in
``training.tables``), the ``--cells`` selection, where a finished cell is stored and the id
of its exported actor (``cell_model_id``: ``t3-n10-m5-ours-s1``, never a shipped model's id).
``training.sweep`` runs the cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from core.artifact import check_model_id
from core.spec import SystemSpec, generate
from training.recipes import default_episodes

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
    recipe: str = "paper"  # training.recipes' (the DQN's: "dqn"); the baselines: none
    mapping: str | None = None  # None: the recipe's


#: In scheduling order: the cheap cells first, so a partial sweep has whole baseline columns.
COLUMNS = (
    Column("baselines-s1", 1, "baselines"), Column("baselines-s2", 2, "baselines"),
    Column("baselines-s3", 3, "baselines"),
    Column("ours-s1", 1, "ppo", "ours"), Column("ours-s2", 2, "ppo", "ours"),
    Column("ours-s3", 3, "ppo", "ours"),
    Column("paper-s1", 1, "ppo"), Column("paper-s2", 2, "ppo"),
    Column("s2naive", 2, "ppo", mapping="naive"), Column("paper-s3", 3, "ppo"),
    Column("dqn-s1", 1, "dqn", "dqn"),
)
COLUMN = {c.name: c for c in COLUMNS}


@dataclass(frozen=True)
class Grid:
    """Rows (N, M), their channel family, the evaluation, and config overrides per learner
    ("paper", "ours", "dqn") or per column ("ours-s2", over its learner's) that stand before
    ``--budget-scale`` (:func:`cell_overrides`)."""
    rows: tuple[tuple[int, int], ...]
    channels: str = "paper"
    eval_slots: int = 10_000
    eval_envs: int = 4
    overrides: dict = field(default_factory=dict)


#: Our recipe on transition channels in Scenarios 2 and 3: the ``pack`` learner distilled from
#: the one-slot teacher (``core.teacher``) before PPO, ``hard-s2-n10-m5``'s until the shipped
#: actors moved to the ``choice`` mapping; the grid's cells so far were run with it.
#: In Scenario 1 the teacher has nothing to search (no SIC plans): the greedy start stays.
TEACHER_START = {"expert": "teacher", "bc_rounds": 10, "bc_envs": 16, "bc_grad_steps": 400,
                 "bc_priority_weight": 100.0}

GRIDS = {
    "paper": Grid(tuple(PAPER_TABLE3)),
    "hard": Grid(tuple(PAPER_TABLE3), channels="transition",
                 overrides={"ours-s2": TEACHER_START, "ours-s3": TEACHER_START}),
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


def cell_model_id(grid_name: str, row, column: str, scale: float) -> str:
    """The id of a cell's exported actor, the one place it is made: ``t3-`` (Table III; the
    grid's name after it for the others: ``t3hard-``, ``t3smoke-``), then the cell as its
    file names it: ``t3-n10-m5-ours-s1``, ``t3-n51-m17-paper-s1-x0.05``. No shipped id
    (``training.common.model_id``'s ``[hard-][paper-]sS[naive]-nN-mM``, ``generalist-sS[...]``)
    starts so, so a cell's actor never shares an id with a model in ``models/``."""
    prefix = "t3" if grid_name == "paper" else f"t3{grid_name}"
    return check_model_id(f"{prefix}-{row_name(row)}-{cell_name(column, scale)}")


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


def cell_overrides(grid: Grid, col: Column) -> dict:
    """The config overrides of ``col``'s cells on ``grid``: its learner's, then its own."""
    return {**grid.overrides.get(col.recipe, {}), **grid.overrides.get(col.name, {})}


def full_episodes(grid: Grid, row, col: Column) -> int:
    """A learner cell's training episodes at budget scale 1: the grid's override, else 800
    for our recipe (PPO after its expert start), else the paper's E (Table II)."""
    override = cell_overrides(grid, col)
    if "episodes" in override:
        return override["episodes"]
    return default_episodes(col.recipe, *row)


def cell_path(out: Path, row, column: str, scale: float) -> Path:
    return out / "cells" / row_name(row) / f"{cell_name(column, scale)}.json"
