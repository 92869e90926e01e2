"""The rerun trace read back from its .rrd: the league table, the comparison views, the styles
and the blueprint that make the policy comparison readable in seconds.
In-process, no service, no viewer."""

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
# greedy is the primary; "twin" plays the greedy again, so it is the best other policy and
# delivers the same packets in every slot: the tie the views must name.
NAMES = BASELINES + ["twin", "mute"]
MINMAX = 5  # rerun.components.AggregationPolicy.MinMax
FOLLOWING, COLLAPSED = 3, 2  # PlayState.Following, PanelState.Collapsed
TABS = 1  # ContainerKind.Tabs


def mute(aoi, csi, slot):
    """Schedules every sensor at 1 nW: every packet is lost, all in the same slot."""
    return Allocation(None, np.full((len(aoi), N, M), 1e-9))


@pytest.fixture(scope="module")
def trace(tmp_path_factory):
    spec = generate(N, M, seed=0)
    policies = [LocalPolicy(x, make_policy(x, spec, 3)) for x in BASELINES]
    policies += [LocalPolicy("twin", make_policy("greedy", spec, 3)), LocalPolicy("mute", mute)]
    world = World.from_spec(spec, 3, n_policies=len(policies), seed=1)
    floor = world.costs.floor()
    bound = max(lower_bounds(spec, 3, world.costs).values())
    path = tmp_path_factory.mktemp("trace") / "trace.rrd"
    rr.set_strict_mode(True)
    try:
        recorder = recording.Recorder(recording.open_recording("save", str(path)), NAMES, N, M,
                                      world.state_dims, spec.gain_levels_array,
                                      spec.radio.p_max_w, floor, bound, flush_every=64)
        res = simulate(world, policies, SLOTS, recorder)
        recorder.close()
    finally:
        rr.set_strict_mode(False)
    return dict(path=str(path), res=res, floor=floor, bound=bound, spec=spec,
                first_csi=World.from_spec(spec, 3, seed=1).csi, p_max=spec.radio.p_max_w,
                static=_static(path), rows=_rows(path), views=_views(path))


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
    """The last blueprint: "views" (view name -> class, origin, contents queries),
    "overrides" ((view name, entity) -> visible_series), "containers" (kind and the display
    names of the children, in order), "tabs" (those of the tab containers), "panel" (the time panel's settings) and "raw" (blueprint
    entity -> component -> value)."""
    reader = RrdReader(str(path))
    fields: dict = {}
    for chunk in reader.stream(store=reader.blueprints()[-1]):
        batch, entity = chunk.to_record_batch(), chunk.entity_path
        for name in batch.schema.names:
            if ":" in name:
                fields.setdefault(entity, {})[name] = batch.column(name)[-1].as_py()

    def name_of(path):
        return (fields.get("/" + path, {}).get("ViewBlueprint:display_name")
                or fields.get("/" + path, {}).get("ContainerBlueprint:display_name") or [None])[0]

    views, overrides, containers = {}, {}, []
    for entity, comps in fields.items():
        if "ViewBlueprint:class_identifier" in comps:
            views[comps["ViewBlueprint:display_name"][0]] = dict(
                kind=comps["ViewBlueprint:class_identifier"][0],
                origin=comps["ViewBlueprint:space_origin"][0],
                query=fields.get(f"{entity}/ViewContents", {}).get("ViewContents:query"))
        if "SeriesLines:visible_series" in comps:
            view, target = entity.split("/ViewContents/overrides/")
            overrides[(name_of(view.lstrip("/")), "/" + target.split("/visualizers/")[0])] = \
                comps["SeriesLines:visible_series"]
        if "ContainerBlueprint:container_kind" in comps:
            containers.append((comps["ContainerBlueprint:container_kind"][0],
                               [name_of(c) for c in comps["ContainerBlueprint:contents"]]))
    return dict(views=views, overrides=overrides, containers=containers,
                tabs=[names for kind, names in containers if kind == TABS],
                panel=fields["/time_panel"], raw=fields)


def _view(trace, name_start: str) -> tuple[str, dict]:
    [(name, view)] = [(k, v) for k, v in trace["views"]["views"].items()
                      if k.startswith(name_start)]
    return name, view


def _averages(res) -> np.ndarray:
    return res.sum_mse.mean(0)


# ---------------------------------------------------------------------- the league table
def test_league_table_names_the_winner_the_tie_and_the_margin(trace):
    res, avg = trace["res"], _averages(trace["res"])
    texts = [x[0] for x in trace["rows"]["/league"]["TextDocument:text"]]
    assert len(texts) == 3  # one per flush: 64 + 64 + 22 slots, updated as the run goes
    lines = texts[-1].splitlines()
    assert avg[0] == avg[3] and avg.argmin() == 0  # greedy and its twin lead, exactly equal
    assert lines[0] == f"## greedy and twin tie: {avg[0]:.6g} each"
    words = lines[2]
    assert words.startswith("greedy and twin deliver the same packets in every slot; ")
    mute_gap = 100 * (avg[4] / avg[0] - 1)
    assert mute_gap >= 100  # losing every packet: printed without decimals
    assert f"mute is {mute_gap:.0f} % worse ({avg[4]:.4g} vs {avg[0]:.4g})" in words
    rows = [x for x in lines if x.startswith("| ") and not x.startswith("| policy")]
    assert [r.split()[1] for r in rows] == [NAMES[i] for i in np.argsort(avg, kind="stable")]
    cells = {r.split()[1]: [c.strip() for c in r.strip("|").split("|")] for r in rows}
    assert cells["greedy"][0] == "greedy (blue)" and cells["twin"][3] == "tie"
    assert cells["mute"][1] == f"{avg[4]:.6g}" and cells["mute"][5] == "0.0 %"
    rate = res.delivered[0].sum() / res.scheduled[0].sum()
    assert cells["greedy"][5] == f"{100 * rate:.1f} %"
    assert cells["greedy"][4] == f"+{100 * (avg[0] / trace['bound'] - 1):.1f} %"


def _slots(t=400):
    """A per-slot sum MSE series near the paper system's floor."""
    return 39.69 + np.random.default_rng(0).exponential(1.0, t)


def test_league_margins_are_paired_over_the_same_slots():
    base = _slots()
    noise = np.random.default_rng(1).normal(0.0, 5.0, len(base))
    noise -= noise.mean()  # noisy is 0.01 worse on average, far inside its interval
    sums = np.column_stack([base * 1.255, base, base * 1.85, base + 0.01 + noise])
    same = np.eye(4, dtype=bool)
    text = recording.league(["ppo", "greedy", "round_robin", "noisy"], sums,
                            np.array([77, 100, 90, 100]), np.array([100, 100, 100, 100]),
                            39.0, same)
    lines = text.splitlines()
    assert lines[0].startswith(f"## greedy is best: {base.mean():.6g} ± ")
    assert f"ppo is 25.5 % worse ({1.255 * base.mean():.4g} vs {base.mean():.4g})" in lines[2]
    assert "round_robin is 85.0 % worse" in lines[2]
    assert "noisy is" in lines[2] and "(within noise)" in lines[2].split("noisy is")[1]
    rows = {r.split()[1]: r for r in lines if r.startswith("| ") and "policy" not in r}
    # ppo is 1.255 x greedy slot by slot: the paired interval is that of 0.255 x greedy.
    paired = recording._half(0.255 * base) / base.mean()
    assert f"+25.5 % ± {recording._pct(paired)}" in rows["ppo"] and "77.0 %" in rows["ppo"]


def test_league_calls_policies_with_the_same_packets_a_tie_and_names_a_loser_s_copy():
    base = _slots()
    sums = np.column_stack([base, base, 2 * base, 2 * base])
    same = np.eye(4, dtype=bool) | np.array([[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1],
                                             [0, 0, 1, 0]], dtype=bool)
    text = recording.league(["ppo", "greedy", "a", "b"], sums, np.ones(4), np.ones(4), 39.0,
                            same)
    assert text.startswith(f"## ppo and greedy tie: {base.mean():.6g} each")
    assert "a is 100 % worse" in text and "b delivers the same packets as a in every slot" in text


# ---------------------------------------------------------------------- the comparison views
def test_the_primary_and_the_best_other_policy_side_by_side(trace):
    views = trace["views"]["views"]
    [lanes] = [names for _, names in trace["views"]["containers"]
               if all(views.get(x, {}).get("kind") == "StateTimeline" for x in names)]
    assert [views[x]["origin"] for x in lanes] == ["/outcome/greedy", "/outcome/twin"]
    assert lanes[0].startswith("greedy: packets; green ok")
    assert lanes[1] == f"twin: the same {recording.WINDOW} slots, the same packets as greedy"
    name, _ = _view(trace, "Running avg sum MSE")
    assert "greedy (blue), wide, = twin (pink) in every slot" in name
    pair = [True, False, False, True, False]  # greedy and twin; the others hidden, listed
    overrides = trace["views"]["overrides"]
    assert overrides[(name, "/excess")] == pair + [True]
    assert overrides[(_view(trace, "Sum MSE")[0], "/slot_excess")] == pair
    states = {v["origin"]: v["query"] for v in trace["views"]["views"].values()
              if v["origin"].startswith("/state/")}
    assert states == {f"/state/s{n}": [f"+ /state/s{n}/true", f"+ /state/s{n}/greedy",
                                       f"+ /state/s{n}/twin"] for n in range(N)}


def test_outcome_lanes_hold_every_packet_by_outcome_and_power(trace):
    res, rows, static = trace["res"], trace["rows"], trace["static"]
    last = len(recording.power_steps(trace["p_max"])) - 1
    mute = rows["/outcome/mute"]["StateChange:state"]
    assert mute == [[f"doomed{last}"] * N] * SLOTS  # 1 nW: the lowest step, lost for sure
    for k, p in enumerate(NAMES):
        states = np.array(rows[f"/outcome/{p}"]["StateChange:state"])
        assert states.shape == (SLOTS, N)
        sent = states != ""
        ok = np.char.startswith(states.astype(str), "ok")
        np.testing.assert_array_equal(sent.sum(0), res.scheduled[k])
        np.testing.assert_array_equal(ok.sum(0), res.delivered[k])
    config = static["/outcome/greedy"]
    values, labels = config["StateConfiguration:values"], config["StateConfiguration:labels"]
    assert len(values) == len(labels) == len(config["StateConfiguration:colors"])
    assert labels[values.index("ok0")] == f"ok {10 * np.log10(trace['p_max'] * 1e3):.0f} dBm"
    doomed = labels[values.index(f"doomed{last}")]
    assert doomed.startswith(f"lost, p_fail ≥ {recording.DOOMED:g}")


def test_heatmaps_are_labelled_classes_with_a_value_on_hover(trace):
    static, rows, spec = trace["static"], trace["rows"], trace["spec"]
    gains = spec.gain_levels_array
    levels = np.abs(np.log(trace["first_csi"])[..., None] - np.log(gains)).argmin(-1)
    np.testing.assert_array_equal(rows["/csi/image"]["SegmentationImage:buffer"][0][0],
                                  levels.ravel())
    [classes] = static["/csi"]["AnnotationContext:context"]
    assert [c["class_description"]["info"]["label"] for c in classes] == \
        [f"{10 * np.log10(g):.0f} dB" for g in gains]
    steps = recording.power_steps(trace["p_max"])
    power = rows["/allocation/mute/image"]["SegmentationImage:buffer"]
    assert {v for slot in power for v in slot[0]} == {len(steps)}  # 1 nW: the lowest class
    info = {c["class_id"]: c["class_description"]["info"]["label"]
            for c in static["/allocation/mute"]["AnnotationContext:context"][0]}
    assert info[0] == "off" and info[len(steps)] == f"≤ {steps[-1]:.0f} dBm"
    assert static["/csi/rows"]["Points2D:labels"] == [f"s{n}" for n in range(N)]


def test_excess_over_the_floor_and_the_bound_per_policy(trace):
    res, floor, bound = trace["res"], trace["floor"], trace["bound"]
    avg = np.cumsum(res.sum_mse, axis=0) / np.arange(1, SLOTS + 1)[:, None]
    excess = np.array(trace["rows"]["/excess"]["Scalars:scalars"])
    np.testing.assert_allclose(excess[:, :-1], avg - floor, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(excess[:, -1], bound - floor)
    slot = np.array(trace["rows"]["/slot_excess"]["Scalars:scalars"])
    np.testing.assert_allclose(slot, res.sum_mse - floor)
    # One entity per comparison, the series in the run's order, the bound last.
    assert trace["static"]["/excess"]["SeriesLines:names"] == NAMES + ["bound"]


def test_sparse_series_are_points_dense_ones_lines_with_minmax(trace):
    static = trace["static"]
    sparse = [f"/failure_probability/{p}" for p in NAMES]
    sparse += [f"/state/s{n}/{p}" for n in range(N) for p in NAMES]
    dense = [f"/{m}/{p}" for m in ("aoi", "mse", "sq_error") for p in NAMES]
    dense += ["/excess", "/slot_excess"] + [f"/state/s{n}/true" for n in range(N)]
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


def test_one_colour_per_sensor_in_every_view_and_a_key(trace):
    static, expected = trace["static"], [_rgba(c) for c in recording.sensor_colors(N)]
    for p in NAMES:
        for entity, kind in [(f"/aoi/{p}", "Lines"), (f"/mse/{p}", "Lines"),
                             (f"/sq_error/{p}", "Lines"), (f"/failure_probability/{p}", "Points")]:
            assert static[entity][f"Series{kind}:colors"] == expected, entity
    assert [static[f"/state/s{n}/true"]["SeriesLines:colors"][0] for n in range(N)] == expected
    assert static["/key"]["Points2D:colors"] == expected
    assert static["/key"]["Points2D:labels"] == [f"sensor {n}" for n in range(N)]
    assert static["/csi/rows"]["Points2D:colors"] == expected


@pytest.mark.parametrize("n, gap", [(10, 60), (20, 25), (50, 5)])
def test_sensor_palette_keeps_sensors_apart(n, gap):
    colors = recording.sensor_colors(n).astype(int)
    distance = np.linalg.norm(colors[:, None] - colors[None], axis=-1)
    assert distance[np.triu_indices(n, 1)].min() > gap


def test_joint_losses_are_logged(trace):
    rows = trace["rows"]
    levels = [x[0] for x in rows["/events/mute"]["TextLog:level"]]
    texts = [x[0] for x in rows["/events/mute"]["TextLog:text"]]
    assert levels == ["ERROR"] * SLOTS
    assert texts[5].startswith(f"slot 5: ALL {N} scheduled packets lost")
    assert ["ERROR"] not in rows["/events/greedy"]["TextLog:level"]


def test_blueprint_opens_on_the_league_and_follows_the_end(trace):
    views, panel = trace["views"]["views"], trace["views"]["panel"]
    assert panel["TimePanelBlueprint:play_state"] == [FOLLOWING]
    assert panel["TimePanelBlueprint:state"] == [COLLAPSED]
    assert views["League table: who wins, by how much"]["origin"] == "/league"
    # Six tabs beside the lanes (they fit at 1366 px), the per-policy views grouped in one.
    assert ["Per sensor", "Channels & power", "Estimates", "Each policy",
            "Check: trace vs actual", "About"] in trace["views"]["tabs"]
    assert NAMES in trace["views"]["tabs"]
    origins = {v["origin"] for v in views.values()}
    assert {f"/allocation/{p}" for p in NAMES} | {"/csi", "/key"} <= origins
    # A sensor key beside the per-sensor views of the two, and in each policy's tab.
    keys = [e for e, c in trace["views"]["raw"].items()
            if c.get("ViewBlueprint:space_origin") == ["/key"]]
    assert len(keys) == 1 + len(NAMES)
