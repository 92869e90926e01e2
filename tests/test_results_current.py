"""The results page's generated tables are current: ``python -m training.report`` over the
shipped cards and ``python -m training.sweep --tables-only`` over the committed cells give the
committed text that docs/results.md includes (no training, no timing: read from
``results/timing.json``); the sweep's actors are under their cells' ids, none a shipped one."""

import json
import re
import shutil
from pathlib import Path

import pytest

from core.artifact import Card
from training import report, tables
from training.grid import cell_model_id

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "results"
SWEEP_FILES = ("table3.md", "table3.csv", "claims.md", "table4.md", "estimate.md")


def test_the_shipped_models_table_is_the_report_of_their_cards():
    assert (RESULTS / "shipped.md").read_text() == report.markdown(REPO / "models") + "\n", \
        "rerun: python -m training.report --out results/shipped.md"


def test_the_sweep_tables_are_what_the_committed_cells_give(tmp_path, capsys):
    shutil.copytree(RESULTS / "cells", tmp_path / "cells")
    shutil.copy(RESULTS / "timing.json", tmp_path / "timing.json")
    written = tables.write_tables("paper", tmp_path)  # no runs/: the figures are kept
    assert {p.name for p in written} == set(SWEEP_FILES)
    assert "fig5a.png: kept" in capsys.readouterr().err
    for name in SWEEP_FILES:
        assert (tmp_path / name).read_text() == (RESULTS / name).read_text(), \
            f"rerun: python -m training.sweep --grid paper --tables-only ({name})"


def test_the_hard_grid_tables_are_what_its_committed_cells_give(tmp_path):
    """The hard grid's, its estimate priced from the paper grid's cells (the sweep's default)."""
    shutil.copytree(RESULTS / "hard" / "cells", tmp_path / "cells")
    written = tables.write_tables("hard", tmp_path, timing=False, reference=RESULTS)
    names = {p.name for p in written} - {"fig5a.png", "fig5b.png"}
    assert names == {"table3.md", "table3.csv", "claims.md", "estimate.md"}
    for name in names:
        assert (tmp_path / name).read_text() == (RESULTS / "hard" / name).read_text(), \
            f"rerun: python -m training.sweep --grid hard --tables-only --no-timing ({name})"


@pytest.mark.parametrize("name", ["shipped.md", "table3.md", "claims.md", "table4.md",
                                  "hard/table3.md", "hard/claims.md"])
def test_the_results_page_includes_the_generated_file(name):
    page = (REPO / "docs" / "results.md").read_text()
    assert re.search(rf'^--8<-- "results/{re.escape(name)}"$', page, re.M)


def test_the_sweep_actors_are_under_their_cells_ids_and_none_is_a_shipped_models():
    """One id for one actor: every committed cell names its actor by ``cell_model_id``, the
    folder and the card's ``id`` say the same, and no id in results/models/ is in models/."""
    records = [json.loads(p.read_text()) for p in sorted(RESULTS.glob("cells/*/*.json"))]
    named = {}
    for r in records:
        if r.get("model") is not None:
            assert r["model"] == cell_model_id(r["grid"], r["row"], r["column"],
                                               r["budget_scale"]), r
            named[r["model"]] = r
    assert len(named) == sum(r.get("model") is not None for r in records)  # no id twice
    swept = {p.name for p in (RESULTS / "models").iterdir() if p.is_dir()}
    shipped = {p.name for p in (REPO / "models").iterdir() if p.is_dir()}
    assert swept and shipped and not swept & shipped
    assert swept <= set(named)  # each folder is one cell's actor
    for name in swept:
        assert Card.model_validate_json(
            (RESULTS / "models" / name / "card.json").read_text()).id == name
    assert set(json.loads((RESULTS / "timing.json").read_text())) <= set(named)
