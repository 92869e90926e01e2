"""training.sweep, training.grid and training.tables: the smoke grid on a local Ray, resume,
selection, tables and the estimate."""

import csv
import math
import io
import json
import re
from pathlib import Path

import pytest

from core.artifact import Card, check_model_id
from training import grid as gr
from training import sweep as sw
from training import tables as tb
from training.common import generalist_id, model_id, paper_episodes

pytestmark = pytest.mark.slow  # trains, runs Ray or starts servers

ROW = (4, 2)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """The whole smoke grid, run once on a local Ray with 2 CPUs."""
    out = tmp_path_factory.mktemp("sweep")
    written = sw.sweep("smoke", out, cpus=2, log=lambda *_: None)
    return out, written


def test_smoke_grid_runs_every_cell_on_local_ray(smoke):
    out, written = smoke
    cells = gr.grid_cells(gr.GRIDS["smoke"])
    assert sorted(r["column"] for r in written) == sorted(c.name for _, c in cells)
    for _, col in cells:
        record = json.loads(gr.cell_path(out, ROW, col.name, 1.0).read_text())
        assert record["row"] == list(ROW) and record["budget_scale"] == 1.0
        if col.kind == "baselines":
            assert set(record["results"]) == {"round_robin", "greedy", "persistent"}
        else:
            envs = 4 if col.kind == "dqn" else 8
            assert record["episodes"] == 16 and record["updates"] == 16 // envs
        if col.kind == "ppo":
            assert record["model"] == f"t3smoke-n4-m2-{col.name}"
            assert (out / "models" / record["model"] / "actor.onnx").is_file()
            card = (out / "models" / record["model"] / "card.json").read_text()
            assert Card.model_validate_json(card).id == record["model"]
    loaded = tb.load_cells(out)
    # our recipe starts exactly at the greedy and keeps its start unless it beats it
    for s in (1, 2, 3):
        greedy = loaded[(ROW, f"baselines-s{s}")]["results"]["greedy"]["mean"]
        assert loaded[(ROW, f"ours-s{s}")]["mean"] <= greedy * 1.02


def test_finished_cells_are_skipped_and_a_lost_cell_resumes(smoke):
    out, _ = smoke
    assert sw.sweep("smoke", out, cpus=2, log=lambda *_: None) == []  # no Ray started
    path = gr.cell_path(out, ROW, "paper-s2", 1.0)
    before = json.loads(path.read_text())
    metrics = out / "runs" / gr.row_name(ROW) / "paper-s2" / "metrics.jsonl"
    logged = metrics.read_text()
    path.unlink()  # as if the sweep was killed before writing it
    [again] = sw.sweep("smoke", out, cpus=2, cells=["paper-s2"], log=lambda *_: None)
    assert again["column"] == "paper-s2" and again["mean"] == before["mean"]
    assert metrics.read_text() == logged  # the finished run, not one update retrained


def test_tables_and_figures_from_the_cells(smoke):
    out, _ = smoke
    files = tb.write_tables("smoke", out)
    names = {p.name for p in files}
    assert names == {"table3.md", "table3.csv", "claims.md", "table4.md", "estimate.md",
                     "fig5a.png", "fig5b.png"}
    table3 = (out / "table3.md").read_text()
    assert "| (4, 2, 2) |" in table3 and "not run" not in table3
    rows = list(csv.DictReader(io.StringIO((out / "table3.csv").read_text())))
    assert len(rows) == len(gr.grid_cells(gr.GRIDS["smoke"]))
    for r in rows:
        assert r["status"] == "done" and float(r["ratio_to_bound"]) >= 1 - 1e-9
    assert "not run" not in (out / "table4.md").read_text()
    timing = json.loads((out / "timing.json").read_text())
    assert all(t["onnx"] > 0 and t["actor"] > t["onnx"] for t in timing.values())
    for name in ("fig5a.png", "fig5b.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_unrun_cells_say_so(tmp_path):
    tb.write_tables("paper", tmp_path, timing=False)
    table3 = (tmp_path / "table3.md").read_text()
    assert len(re.findall(r"^\| \(\d+, \d+, [\d.]+\) \|", table3, re.M)) == 3 * 16
    assert "not enumerable" in table3 and "46.62" in table3  # the paper's DQN at (6,3)
    rows = list(csv.DictReader(io.StringIO((tmp_path / "table3.csv").read_text())))
    assert {r["status"] for r in rows} == {"not run"}


def test_dqn_cells_only_where_enumerable():
    rows = {r for r, c in gr.grid_cells(gr.GRIDS["paper"]) if c.kind == "dqn"}
    assert rows == {(6, 3), (10, 5), (10, 4)}  # 120, 30240 and 5040 actions; (15,5): 360360


SHIPPED_STYLE = re.compile(r"(hard-|small-)?(paper-)?s\d(naive|value)?-n\d+-m\d+"
                           r"|generalist-s\d+(value-n\d+-m\d+)?")


def test_a_cells_actor_id_names_its_cell_and_is_never_a_shipped_models():
    """One id for one actor: ``cell_model_id`` is one id per (grid, cell, budget), valid, and
    none is an id ``training.common.model_id`` makes or a folder in models/."""
    shipped = {p.name for p in (Path(__file__).resolve().parents[1] / "models").iterdir()}
    assert shipped and all(SHIPPED_STYLE.fullmatch(m) for m in shipped if "-n" in m
                           or m.startswith("generalist-"))  # the pattern is the shipped one
    ids, count = set(), 0
    for name, grid in gr.GRIDS.items():
        for row, col in gr.grid_cells(grid):
            made = {model_id(s, *row, mapping, recipe, hard) for s in (1, 2, 3)
                    for mapping in ("proposed", "naive") for recipe in ("ours", "paper")
                    for hard in (False, True)} | {generalist_id(s) for s in (1, 2, 3)}
            for scale in (1.0, 0.5, 0.05):
                mid = gr.cell_model_id(name, row, col.name, scale)
                assert check_model_id(mid) == mid and mid.startswith("t3")
                assert not SHIPPED_STYLE.fullmatch(mid) and mid not in made | shipped
                ids.add(mid)
                count += 1
    assert len(ids) == count  # no two cells share one
    assert gr.cell_model_id("paper", (10, 5), "ours-s1", 1.0) == "t3-n10-m5-ours-s1"
    assert gr.cell_model_id("paper", (51, 17), "paper-s1", 0.05) == "t3-n51-m17-paper-s1-x0.05"
    assert gr.cell_model_id("hard", (6, 3), "s2naive", 1.0) == "t3hard-n6-m3-s2naive"


def test_cells_selection_narrows_and_names_mistakes():
    cells = gr.grid_cells(gr.GRIDS["paper"])
    picked = gr.select(cells, ["n10-m5,n20-m10", "paper-s1,baselines-s1"])
    assert {(gr.row_name(r), c.name) for r, c in picked} == {
        ("n10-m5", "paper-s1"), ("n10-m5", "baselines-s1"), ("n20-m10", "paper-s1"),
        ("n20-m10", "baselines-s1")}
    one = gr.select(cells, ["n6-m3/dqn-s1,n20-m10/ours-s2"])
    assert {(gr.row_name(r), c.name) for r, c in one} == {("n6-m3", "dqn-s1"),
                                                           ("n20-m10", "ours-s2")}
    with pytest.raises(ValueError, match="--cells: unknown \\['n7-m3'\\]"):
        gr.select(cells, ["n7-m3"])


def test_bad_options_exit_with_one_line():
    with pytest.raises(SystemExit, match="--budget-scale"):
        sw.main(["--grid", "smoke", "--budget-scale", "0"])
    with pytest.raises(SystemExit, match="--cells: unknown"):
        sw.main(["--grid", "smoke", "--cells", "n9-m9"])


def _baseline(row, wall_s, scale=1.0, mean=10.0):
    return {"row": list(row), "column": "baselines-s1", "kind": "baselines", "scenario": 1,
            "budget_scale": scale, "wall_s": wall_s, "best": "greedy",
            "results": {"greedy": {"mean": mean, "ci95": [mean, mean]}},
            "lower_bounds": {"floor": 5.0}}


def test_the_largest_budget_of_a_cell_is_the_one_shown(tmp_path):
    for scale, mean in ((0.1, 30.0), (1.0, 20.0), (0.5, 25.0)):
        path = gr.cell_path(tmp_path, ROW, "baselines-s1", scale)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(_baseline(ROW, 1.0, scale, mean)))
    [record] = tb.load_cells(tmp_path).values()
    assert record["budget_scale"] == 1.0 and record["results"]["greedy"]["mean"] == 20.0


def test_estimate_scales_measured_cells_by_the_input_size():
    grid = gr.Grid(((4, 2), (8, 4)))
    cells = {((4, 2), "baselines-s1"): _baseline((4, 2), wall_s=36.0)}
    seconds, unknown = tb.cell_seconds(grid, cells)
    assert seconds == {((8, 4), "baselines-s1"): 144.0}  # (8,4): 4x the inputs of (4,2)
    assert "n8-m4 paper-s1" in unknown and "n4-m2 baselines-s1" not in unknown
    assert "| 2 | 0.0 h |" in tb.estimate(grid, cells, machines=(2,), cores=1)


def test_estimate_lists_each_cell_and_the_cluster_command():
    grid = gr.Grid(((4, 2), (8, 4)))
    cells = {((4, 2), "baselines-s1"): _baseline((4, 2), wall_s=36.0)}
    seconds, _ = tb.cell_seconds(grid, cells)
    assert seconds == {((8, 4), "baselines-s1"): 144.0}
    text = tb.estimate(grid, cells, command="python -m training.sweep --grid hard")
    assert "python -m training.sweep --grid hard --address ray://HEAD:10001 --out OUT" in text
    assert "| (N, M) | baselines-s1 |" in text and "| (8, 4) | 0.04 |" in text
    assert "| (4, 2) |" not in text  # its one estimable cell ran at full budget


def test_estimate_borrows_the_columns_it_has_not_measured_from_a_reference_grid():
    grid = gr.Grid(((4, 2), (8, 4)))
    own = {((8, 4), "baselines-s1"): _baseline((8, 4), wall_s=50.0)}
    reference = {((4, 2), "baselines-s1"): _baseline((4, 2), wall_s=36.0),
                 ((4, 2), "baselines-s2"): dict(_baseline((4, 2), wall_s=10.0),
                                                column="baselines-s2", scenario=2)}
    seconds, unknown = tb.cell_seconds(grid, own, reference)
    # baselines-s1 is measured here ((8,4) done, (4,2): 50 s scaled by 1/4); baselines-s2
    # only in the reference ((4,2): 10 s, (8,4): 40 s)
    assert seconds == pytest.approx({((4, 2), "baselines-s1"): 12.5,
                                     ((4, 2), "baselines-s2"): 10.0,
                                     ((8, 4), "baselines-s2"): 40.0})
    assert "n4-m2 baselines-s2" not in unknown and "n4-m2 paper-s1" in unknown
    assert "(here or in paper)" in tb.estimate(grid, own, reference=reference,
                                              reference_name="paper")


def test_estimate_of_a_cell_run_at_a_smaller_budget_uses_its_own_cost():
    grid = gr.Grid(((6, 3),))
    e = paper_episodes(6, 3)  # 2122
    dqn = {"row": [6, 3], "column": "dqn-s1", "kind": "dqn", "scenario": 1,
           "budget_scale": 0.1, "slots": 212 * 128, "train_s": 212.0, "eval_s": 30.0,
           "lower_bounds": {"floor": 1.0}}
    seconds, unknown = tb.cell_seconds(grid, {((6, 3), "dqn-s1"): dqn})
    assert seconds == pytest.approx({((6, 3), "dqn-s1"): e + 30.0})  # 1 s an episode, the eval
    assert "n6-m3 dqn-s1" not in unknown and "n6-m3 paper-s1" in unknown


def test_the_bound_comes_from_any_cell_of_the_row_and_scenario():
    learner = {"row": [4, 2], "column": "paper-s3", "kind": "ppo", "scenario": 3,
               "budget_scale": 0.5, "mean": 30.0, "ci95": [29.0, 31.0],
               "lower_bounds": {"floor": 12.0}}
    cells = {((4, 2), "paper-s3"): learner}
    assert tb.bound(cells, (4, 2), 3) == 12.0
    assert tb.bound(cells, (4, 2), 2) is None
    assert tb._mark(cells, (4, 2), "paper-s3") == "30.00 (2.50x) [budget x0.5]"


def test_a_diverged_actor_is_reported_not_a_crash():
    record = {"row": [4, 2], "column": "paper-s1", "kind": "ppo", "scenario": 1,
              "budget_scale": 1.0, "mean": "inf", "ci95": ["nan", "inf"], "episodes": 16,
              "lower_bounds": {"floor": 10.0}}
    assert sw._summary(record) == "inf after 16 episodes"
    assert tb._mark({((4, 2), "paper-s1"): record}, (4, 2), "paper-s1") == "inf"


def test_the_hard_grid_draws_transition_channels_and_names_its_models():
    from training.common import is_hard
    assert is_hard(gr.system(gr.GRIDS["hard"], ROW))
    assert not is_hard(gr.system(gr.GRIDS["paper"], ROW))
    assert gr.GRIDS["hard"].rows == gr.GRIDS["paper"].rows
    hard, paper = (tb.table3_markdown(gr.GRIDS[g], {}) for g in ("hard", "paper"))
    assert "46.62" in paper and "46.62" not in hard  # the paper's numbers: paper channels only


def test_a_failing_cell_is_reported_and_left_for_the_next_run(tmp_path, monkeypatch):
    """A cell whose task raises (a grid only the driver knows) is written nowhere, and the
    command exits non-zero naming it."""
    monkeypatch.setitem(gr.GRIDS, "broken", gr.Grid(((4, 2),)))
    with pytest.raises(SystemExit, match="1 cells failed \\(n4-m2/baselines-s1\\)"):
        sw.main(["--grid", "broken", "--out", str(tmp_path), "--cpus", "1",
                 "--cells", "n4-m2/baselines-s1", "--no-timing"])
    assert not gr.cell_path(tmp_path, (4, 2), "baselines-s1", 1.0).exists()


def test_a_cell_line_prints_its_mean_as_the_tables_do():
    record = {"kind": "ppo", "mean": 1.5483760840580157e25, "episodes": 16}
    assert sw._summary(record) == "1.55e+25 after 16 episodes"
    baselines = {"kind": "baselines", "best": "greedy", "results": {"greedy": {"mean": 22.6949}}}
    assert sw._summary(baselines) == "best baseline greedy 22.69"


def test_the_hard_grid_distils_our_recipe_from_the_teacher_in_scenarios_2_and_3():
    from training.recipes import compose
    for grid_name, experts in (("hard", ("greedy", "teacher", "teacher")),
                               ("paper", ("greedy", "greedy", "greedy"))):
        grid = gr.GRIDS[grid_name]
        for scenario, want in zip((1, 2, 3), experts):
            col = gr.COLUMN[f"ours-s{scenario}"]
            overrides = gr.cell_overrides(grid, col)
            cfg = compose(col.recipe, scenario, gr.system(grid, ROW), **overrides).cfg
            assert cfg.cloning.expert == want, (grid_name, scenario)
            if want == "teacher":
                assert cfg.cloning.bc_rounds == 10 and cfg.cloning.bc_envs == 16
    both = gr.Grid(((4, 2),), overrides={"ours": {"bc_rounds": 1, "bc_envs": 4},
                                         "ours-s2": {"bc_rounds": 10}})
    assert gr.cell_overrides(both, gr.COLUMN["ours-s2"]) == {"bc_rounds": 10, "bc_envs": 4}
    assert gr.cell_overrides(both, gr.COLUMN["ours-s3"]) == {"bc_rounds": 1, "bc_envs": 4}


def _cell(column: str, mean: float, half: float, scale: float = 1.0) -> dict:
    """A finished cell's record as the tables read it: ``mean`` +- ``half`` (95%)."""
    ci = [mean - half, mean + half]
    if gr.COLUMN[column].kind == "baselines":
        return {"kind": "baselines", "best": "greedy", "budget_scale": scale,
                "results": {"greedy": {"mean": mean, "ci95": ci}}, "lower_bounds": {"floor": 1.0}}
    return {"kind": "ppo", "mean": mean, "ci95": ci, "budget_scale": scale,
            "lower_bounds": {"floor": 1.0}}


def test_a_claim_is_held_refuted_a_tie_untestable_or_not_run_by_the_cells():
    row = (6, 3)
    cells = {(row, c): _cell(c, m, h) for c, m, h in (
        ("paper-s1", 50.0, 1.0), ("paper-s2", 40.0, 1.0), ("paper-s3", 30.0, 1.0),
        ("s2naive", 40.5, 1.0), ("baselines-s2", 24.0, 0.5), ("baselines-s3", 24.2, 0.5))}
    assert tb._claim(cells, row, [("paper-s3", "paper-s2"), ("paper-s2", "paper-s1")]) == \
        "held (0.75x, 0.80x)"
    assert tb._claim(cells, row, [("paper-s2", "s2naive")]) == "tie (0.99x)"  # overlapping
    assert tb._claim(cells, row, [("paper-s1", "paper-s3")]) == "refuted (1.67x)"
    assert tb._claim(cells, row, [("ours-s3", "ours-s2")]) == "not run (ours-s3)"
    assert tb._best(cells, row, 3) == "baselines-s3"  # the cheapest S3 cell of the row
    cells[(row, "paper-s3")] = _cell("paper-s3", math.inf, math.nan, scale=0.05)
    assert tb._claim(cells, row, [("paper-s3", "paper-s2")]) == \
        "refuted (diverged) [budget x0.05]"
    cells[(row, "s2naive")] = _cell("s2naive", 1e30, 1e31)  # diverged: its interval says nothing
    assert tb._claim(cells, row, [("paper-s2", "s2naive")]) == "held (4e-29x)"
    assert tb._claim(cells, row, [("paper-s3", "s2naive")]).startswith("untestable")
    cells[(row, "s2naive")] = _cell("s2naive", 40.5, 1.0)
    table = tb.claims_markdown(gr.Grid((row, (10, 5))), cells)
    assert "| (6, 3, 2) | tie (0.99x) | refuted (diverged, 0.80x) [budget x0.05] |" in table
    assert "| (10, 5, 2) | not run (paper-s2) |" in table
    assert "| rows | 0 held / 0 refuted / 1 tie / 0 untestable / 1 not run |" in table
