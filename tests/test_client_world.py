"""The client's physics (clients.world) and its rerun logging, in-process: no service needed."""

from __future__ import annotations

import numpy as np
import pytest
import rerun as rr
from traces import PER_FLUSH, expected_entities, rows_per_entity, slot_rows

from clients import recording
from clients.simulate import simulate, summarize
from clients.world import LocalPolicy, World
from core.env import Simulator
from core.mapping import Allocation
from core.policies import make_policy
from core.spec import generate


pytestmark = pytest.mark.usefixtures("one_blas_thread")


@pytest.fixture(scope="module")
def spec():
    return generate(4, 2, seed=0)


def cyclic(name: str, scenario: int, n: int, m: int, per_slot: int, p_max: float):
    """A fixed schedule, free to evaluate: slot t puts sensors (t*k + j) % N on channel j."""

    def fn(aoi, csi, slot):
        channel = np.full(n, -1)
        for j in range(per_slot):
            channel[(slot * per_slot + j) % n] = j % m
        if scenario == 3:
            power = np.zeros((n, m))
            power[channel >= 0, channel[channel >= 0]] = p_max
            return Allocation(None, power[None])
        return Allocation(channel[None], np.where(channel >= 0, p_max, 0.0)[None])

    return LocalPolicy(name, fn)


@pytest.mark.parametrize("scenario", [1, 2, 3])
def test_world_sees_the_channels_and_decoding_luck_of_core_env(spec, scenario):
    """Same seed, same policy: the client's AoI and CSI equal core.env's in every slot."""
    policy = make_policy("round_robin", spec, scenario)
    world = World.from_spec(spec, scenario, n_policies=1, seed=5)
    sim = Simulator(spec, scenario, 1)
    sim.seed(5)
    sim.reset_rows([0])
    for t in range(150):
        aoi, csi = world.observe()
        assert np.array_equal(aoi[0], sim.aoi[0]) and np.array_equal(csi, sim.gains[0]), t
        allocation = policy(aoi, csi[None], t)
        record = world.step([allocation[0]])
        _, delivered = sim.step(allocation)
        assert np.array_equal(record.delivered[0], delivered[0])


def test_actual_squared_error_matches_covariance_trace(spec):
    """Over a long run, mean |x_hat - x|^2 equals mean sum_n Tr(f^tau_n(P_bar_n)).

    Tolerance. Given the AoI, the remote error is exactly N(0, f^tau(P_bar)) (the sensor's
    filter starts stationary and deliveries depend on channels and decoding draws only), so
    D_t = sum_n |e_n(t)|^2 - J(t) has mean 0. Slots are correlated (one outage shares one
    error), so the standard error of mean(D) is estimated from 20 batch means of 200 slots,
    far longer than an outage here (mean AoI < 3): the batch means are close to independent
    and the t statistic follows Student's t with 19 dof, so |t| > 4 has probability < 1e-3
    (and the seed is fixed: the test is deterministic). The same check on the normalised
    error |e_n|^2 / J_n(tau_n), whose conditional mean is 1 and variance <= 2 whatever the
    tails of J, must hold too; its standard error is < 2 % here. Power: with the AoI one slot
    off (J(tau +- 1), a timing bug between delivery, AoI and cost) the normalised error is
    rejected by a wide margin (|t| > 20).
    """
    n, m, p_max = spec.n_sensors, spec.n_channels, spec.radio.p_max_w
    policies = [cyclic("two_per_slot", 1, n, m, 2, p_max),
                cyclic("one_per_slot", 1, n, m, 1, p_max)]
    world = World.from_spec(spec, 1, n_policies=2, seed=3)
    slots, batches = 4000, 20
    sq, tr = np.empty((slots, 2)), np.empty((slots, 2))
    ratio, ratio_off = np.empty((slots, 2)), np.empty((2, slots, 2))
    for t in range(slots):
        aoi, csi = world.observe()
        rec = world.step([p.allocate(aoi[k], csi, world.slot) for k, p in enumerate(policies)])
        sq[t], tr[t] = rec.sq_error.sum(-1), rec.mse.sum(-1)
        ratio[t] = (rec.sq_error / rec.mse).mean(-1)
        for j, shift in enumerate((1, -1)):
            ratio_off[j, t] = (rec.sq_error / world.costs(rec.aoi + shift)).mean(-1)

    def stderr(x):
        return x.reshape(batches, -1).mean(1).std(ddof=1) / np.sqrt(batches)

    def t_stat(x):
        return x.mean() / stderr(x)

    for k in range(2):
        d = sq[:, k] - tr[:, k]
        assert abs(t_stat(d)) < 4, policies[k].name
        assert stderr(d) < 0.05 * tr[:, k].mean()  # informative: the SE is < 5 % of the mean
        assert abs(t_stat(ratio[:, k] - 1)) < 4
        assert stderr(ratio[:, k]) < 0.02
        for j in range(2):  # the AoI one slot off is rejected
            assert abs(t_stat(ratio_off[j, :, k] - 1)) > 20


def test_same_seed_same_trace_and_common_random_numbers(spec):
    n, m, p_max = spec.n_sensors, spec.n_channels, spec.radio.p_max_w
    make = {"two": lambda: cyclic("two", 2, n, m, 2, p_max),
            "three": lambda: cyclic("three", 2, n, m, 3, p_max)}

    def run(names, seed):
        pols = [make[x]() for x in names]
        world = World.from_spec(spec, 2, n_policies=len(pols), seed=seed)
        records = []
        for _ in range(60):
            aoi, csi = world.observe()
            records.append(world.step([p.allocate(aoi[k], csi, world.slot)
                                       for k, p in enumerate(pols)]))
        return records

    a, b = run(["two", "three"], 9), run(["two", "three"], 9)
    for ra, rb in zip(a, b):
        for field in ("csi", "aoi", "sq_error", "delivered", "power", "state", "estimate"):
            assert np.array_equal(getattr(ra, field), getattr(rb, field)), field
    # CRN: a policy run alone on the same seed lives through exactly what it did in company.
    alone = run(["three"], 9)
    for ra, rc in zip(a, alone):
        assert np.array_equal(ra.csi, rc.csi) and np.array_equal(ra.state, rc.state)
        assert np.array_equal(ra.aoi[1], rc.aoi[0])
        assert np.array_equal(ra.sq_error[1], rc.sq_error[0])
    assert not np.array_equal(np.array([r.aoi[0] for r in a]), np.array([r.aoi[1] for r in a]))
    other = run(["two", "three"], 10)
    assert not all(np.array_equal(x.csi, y.csi) for x, y in zip(a, other))


def test_plants_of_different_sizes_and_a_diverging_estimate():
    """Padding handles l_n != l_m; a never-served unstable plant goes to inf, warning-free."""
    base = generate(2, 1, seed=1)
    plants = base.plant_matrices()
    scalar = (np.array([[2.0]]), np.eye(1), np.eye(1), np.eye(1))
    world = World([plants[0], scalar], base.transitions_array, base.gain_levels_array,
                  base.radio, 1, seed=0)
    never = Allocation(np.array([0, -1]), np.array([base.radio.p_max_w, 0.0]))
    with np.errstate(all="raise"):
        for _ in range(700):  # 2^(2 tau) overflows near tau = 512
            rec = world.step([never])
    assert world.state_dims == [2, 1] and rec.estimate.shape == (1, 2, 2)
    assert np.isfinite(rec.sq_error[0, 0]) and not np.isfinite(rec.sq_error[0, 1])
    assert rec.aoi[0, 1] == 700


def test_recording_holds_every_entity_one_row_per_slot(spec, tmp_path):
    rr.set_strict_mode(True)  # a dropped column or a bad component is an error, not a warning
    try:
        names = ["round_robin", "persistent"]
        pols = [LocalPolicy(x, make_policy(x, spec, 3)) for x in names]
        world = World.from_spec(spec, 3, n_policies=2, seed=2)
        path = tmp_path / "trace.rrd"
        recorder = recording.Recorder(recording.open_recording("save", str(path)), names, 4, 2,
                                      world.state_dims, spec.gain_levels_array,
                                      spec.radio.p_max_w, world.costs.floor(), world.costs.floor(),
                                      about="# test", flush_every=64)
        res = simulate(world, pols, 130, recorder)  # 64 + 64 + 2: the last flush is partial
        recorder.close()
    finally:
        rr.set_strict_mode(False)
    rows, static = rows_per_entity(path)
    assert set(rows) == expected_entities(names, 4) | PER_FLUSH
    assert set(slot_rows(rows).values()) == {130} and rows["/league"] == 3  # one per flush
    assert {"/about", "/csi", "/csi/image", "/aoi/round_robin"} <= static
    # The image columns carry the right shapes and values: gain level indices, sensor-major.
    from rerun.chunk import RrdReader

    first = World.from_spec(spec, 3, n_policies=2, seed=2).csi
    levels = np.abs(np.log(first)[..., None] - np.log(spec.gain_levels_array)).argmin(-1)
    ids = {}
    for chunk in RrdReader(str(path)).store().stream():
        if chunk.entity_path == "/csi/image" and not chunk.is_static:
            batch = chunk.to_record_batch()
            ids.update(zip(batch.column("slot").to_pylist(),
                           batch.column("SegmentationImage:buffer").to_pylist()))
    assert len(ids) == 130
    np.testing.assert_array_equal(ids[0][0], levels.ravel())
    summary = summarize(res, model="local")
    assert [p["name"] for p in summary["policies"]] == names
    assert summary["slots"] == 130 and summary["policies"][0]["latency_ms"] is None


def test_ctrl_c_ends_the_run_with_the_slots_played(spec):
    n, m, p_max = spec.n_sensors, spec.n_channels, spec.radio.p_max_w
    inner = cyclic("two", 1, n, m, 2, p_max)

    def fn(aoi, csi, slot):
        if slot == 7:
            raise KeyboardInterrupt
        return inner._fn(aoi, csi, slot)

    res = simulate(World.from_spec(spec, 1, seed=0), [LocalPolicy("two", fn)], 50)
    assert res.interrupted and res.slots == 7
    summary = summarize(res)
    assert summary["slots"] == 7 and summary["interrupted"]
    assert summary["policies"][0]["mean_aoi"] >= 1
