"""The rerun trace read back from its .rrd: the entities, styles and blueprint that make the
policy comparison readable (issue 12). In-process, no service, no viewer."""

from __future__ import annotations

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from clients import recording
from clients.simulate import simulate
from clients.world import LocalPolicy, World
from core.mapping import Allocation
from core.policies import lower_bounds, make_policy
from core.spec import generate

pytestmark = pytest.mark.usefixtures("one_blas_thread")

SLOTS, N, M = 150, 4, 2
BASELINES = ["greedy", "round_robin", "persistent"]
MINMAX = 5  # rerun.components.AggregationPolicy.MinMax
FOLLOWING, COLLAPSED = 3, 2  # PlayState.Following, PanelState.Collapsed


def mute(aoi, csi, slot):
    """Schedules every sensor at 1 nW: every packet is lost, all in the same slot."""
    return Allocation(None, np.full((len(aoi), N, M), 1e-9))


@pytest.fixture(scope="module")
def trace(tmp_path_factory):
    spec = generate(N, M, seed=0)
    names = BASELINES + ["mute"]
    policies = [LocalPolicy(x, make_policy(x, spec, 3)) for x in BASELINES]
    policies.append(LocalPolicy("mute", mute))
    world = World.from_spec(spec, 3, n_policies=len(policies), seed=1)
    floor = world.costs.floor()
    bound = max(lower_bounds(spec, 3, world.costs).values())
    path = tmp_path_factory.mktemp("trace") / "trace.rrd"
    rr.set_strict_mode(True)
    try:
        recorder = recording.Recorder(recording.open_recording("save", str(path)), names, N, M,
                                      world.state_dims, spec.gain_levels_array,
                                      spec.radio.p_max_w, floor, bound, flush_every=64)
        res = simulate(world, policies, SLOTS, recorder)
        recorder.close()
    finally:
        rr.set_strict_mode(False)
    return dict(path=str(path), names=names, res=res, floor=floor, bound=bound,
                p_max=spec.radio.p_max_w, static=_static(path), rows=_rows(path),
                views=_views(path))


def _static(path) -> dict:
    """Entity -> component -> the last static value logged."""
    out: dict = {}
    for chunk in RrdReader(str(path)).store().stream():
        if chunk.is_static:
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                if ":" in name:
                    out.setdefault(chunk.entity_path, {})[name] = batch.column(name)[-1].as_py()
    return out


def _rows(path) -> dict:
    """Entity -> component -> values ordered by slot."""
    parts: dict = {}
    for chunk in RrdReader(str(path)).store().stream():
        if not chunk.is_static:
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                if ":" in name:
                    parts.setdefault(chunk.entity_path, {}).setdefault(name, []).extend(
                        zip(batch.column("slot").to_pylist(), batch.column(name).to_pylist()))
    return {e: {c: [v for _, v in sorted(rows, key=lambda r: r[0])] for c, rows in comps.items()}
            for e, comps in parts.items()}


def _views(path) -> dict:
    """The last blueprint: view name -> origin, overrides (entity -> visible_series), and
    the time panel's settings under "time_panel"."""
    reader = RrdReader(str(path))
    views, overrides, panel = {}, {}, {}
    for chunk in reader.stream(store=reader.blueprints()[-1]):
        batch, entity = chunk.to_record_batch(), chunk.entity_path
        names = batch.schema.names
        if "ViewBlueprint:display_name" in names:
            for name, origin in zip(batch.column("ViewBlueprint:display_name").to_pylist(),
                                    batch.column("ViewBlueprint:space_origin").to_pylist()):
                views.setdefault(name[0], []).append((entity, origin[0]))
        if "SeriesLines:visible_series" in names:
            view, target = entity.split("/ViewContents/overrides/")
            overrides[(view, "/" + target.split("/visualizers/")[0])] = \
                batch.column("SeriesLines:visible_series")[-1].as_py()
        if entity == "/time_panel":
            panel.update({n: batch.column(n)[-1].as_py()[0] for n in names if ":" in n})
    return dict(views=views, overrides=overrides, panel=panel)


def _override(trace, name_start: str, entity: str):
    [(view, _)] = [v for name, vs in trace["views"]["views"].items()
                   if name.startswith(name_start) for v in vs]
    return trace["views"]["overrides"][(view, entity)]


def test_excess_over_the_floor_and_the_bound_per_policy(trace):
    res, floor, bound = trace["res"], trace["floor"], trace["bound"]
    avg = np.cumsum(res.sum_mse, axis=0) / np.arange(1, SLOTS + 1)[:, None]
    excess = np.array(trace["rows"]["/excess"]["Scalars:scalars"])
    np.testing.assert_allclose(excess[:, :-1], avg - floor, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(excess[:, -1], bound - floor)
    logs = np.array(trace["rows"]["/excess_log10"]["Scalars:scalars"], dtype=float)
    positive = excess > 1e-9 * floor
    np.testing.assert_allclose(logs[positive], np.log10(excess[positive]))
    assert np.isnan(logs[~positive]).all()
    slot = np.array(trace["rows"]["/slot_excess"]["Scalars:scalars"])
    np.testing.assert_allclose(slot, res.sum_mse - floor)
    # One entity per comparison, the series in the run's order (the legend's order), each
    # name carrying the final running average; the bound last.
    for entity in ("/excess", "/excess_log10"):
        names = trace["static"][entity]["SeriesLines:names"]
        assert [x.split()[0] for x in names] == trace["names"] + ["bound"]
        assert names[0] == f"greedy {avg[-1, 0]:.6g}"


def test_far_policies_leave_the_linear_views_and_stay_in_the_log_view(trace):
    res = trace["res"]
    near = recording.near_policies(res.sum_mse.mean(0))
    assert near[0] and not near[-1]  # greedy leads; the mute policy is far behind
    assert _override(trace, "Leaders vs bound", "/excess") == near + [True]
    assert _override(trace, "Sum MSE − floor in each slot", "/slot_excess") == near
    bound_drawn = trace["bound"] > trace["floor"]
    assert _override(trace, "log10(avg sum MSE", "/excess_log10") == [True] * 4 + [bound_drawn]


def test_sparse_series_are_points_dense_ones_lines_with_minmax(trace):
    static = trace["static"]
    sparse = [f"/{m}/{p}" for m in ("failure_probability", "delivered", "lost")
              for p in trace["names"]]
    sparse += [f"/state/s{n}/{p}" for n in range(N) for p in trace["names"]]
    dense = [f"/{m}/{p}" for m in ("aoi", "mse", "sq_error") for p in trace["names"]]
    dense += ["/excess", "/excess_log10", "/slot_excess"] + [f"/state/s{n}/true" for n in range(N)]
    for entity in sparse:
        comps = static[entity]
        assert "SeriesPoints:markers" in comps or "SeriesPoints:colors" in comps, entity
        assert not any(c.startswith("SeriesLines:") for c in comps), entity
    for entity in dense:
        assert static[entity]["SeriesLines:aggregation_policy"] == [MINMAX], entity
    # Idle slots are NaN: the points really are sparse (persistent sends one packet a slot).
    fail = np.array(trace["rows"]["/failure_probability/persistent"]["Scalars:scalars"],
                    dtype=float)
    assert np.isfinite(fail).sum(1).tolist() == [1] * SLOTS


def _rgba(color) -> int:
    return int.from_bytes(bytes([*color, 255]), "big")


def test_one_colour_per_sensor_in_every_view(trace):
    static, expected = trace["static"], [_rgba(c) for c in recording.sensor_colors(N)]
    for p in trace["names"]:
        for entity, kind in [(f"/aoi/{p}", "Lines"), (f"/mse/{p}", "Lines"),
                             (f"/sq_error/{p}", "Lines"), (f"/failure_probability/{p}", "Points"),
                             (f"/delivered/{p}", "Points")]:
            assert static[entity][f"Series{kind}:colors"] == expected, entity
    assert [static[f"/state/s{n}/true"]["SeriesLines:colors"][0] for n in range(N)] == expected


@pytest.mark.parametrize("n, gap", [(10, 60), (20, 25), (50, 5)])
def test_sensor_palette_keeps_sensors_apart(n, gap):
    colors = recording.sensor_colors(n).astype(int)
    distance = np.linalg.norm(colors[:, None] - colors[None], axis=-1)
    assert distance[np.triu_indices(n, 1)].min() > gap


def test_joint_losses_are_marked_and_logged(trace):
    rows = trace["rows"]
    levels = [x[0] for x in rows["/events/mute"]["TextLog:level"]]
    texts = [x[0] for x in rows["/events/mute"]["TextLog:text"]]
    assert levels == ["ERROR"] * SLOTS
    assert texts[5].startswith(f"slot 5: ALL {N} scheduled packets lost")
    lost = np.array(rows["/lost/mute"]["Scalars:scalars"], dtype=float)
    np.testing.assert_array_equal(lost, np.tile(np.arange(N), (SLOTS, 1)))
    assert ["ERROR"] not in rows["/events/greedy"]["TextLog:level"]
    assert trace["static"]["/lost/mute"]["SeriesPoints:markers"] == [4] * N  # crosses


def test_heatmaps_in_db_with_a_colour_scale(trace):
    static, rows = trace["static"], trace["rows"]
    hi = 10 * np.log10(trace["p_max"] * 1e3)
    lo = hi - recording.POWER_SPAN_DB
    for p in trace["names"]:
        np.testing.assert_allclose(static[f"/allocation/{p}"]["Tensor:value_range"], [[lo, hi]])
    [ramp] = static["/legend/allocation"]["Tensor:data"]
    assert ramp["shape"] == [1, recording.RAMP]
    mute_power = rows["/allocation/mute"]["Tensor:data"][0][0]
    values = np.array(mute_power["buffer"][1] if isinstance(mute_power["buffer"], tuple)
                      else mute_power["buffer"])
    np.testing.assert_allclose(values, lo, rtol=1e-6)  # 1 nW: below the scale, drawn as off
    assert "/legend/csi" in static


def test_blueprint_follows_the_end_and_shows_every_state(trace):
    views, panel = trace["views"]["views"], trace["views"]["panel"]
    assert panel["TimePanelBlueprint:play_state"] == FOLLOWING
    assert panel["TimePanelBlueprint:state"] == COLLAPSED
    states = {origin for name, vs in views.items() for _, origin in vs
              if origin.startswith("/state/")}
    assert states == {f"/state/s{n}" for n in range(N)}
    for p in trace["names"]:
        assert (f"/allocation/{p}" in {o for vs in views.values() for _, o in vs})
