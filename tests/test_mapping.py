"""core.mapping: the four virtual -> real mappings of DESIGN."""

import numpy as np
import pytest

from core.mapping import channel_bits, to_allocation, virtual_dim

P = 0.2


@pytest.mark.parametrize("n,m", [(6, 3), (10, 5), (3, 5), (50, 25)])
def test_oma_exactly_min_m_n_distinct_channels(n, m):
    rng = np.random.default_rng(n + m)
    a = rng.normal(size=(200, n)) * 3
    alloc = to_allocation(1, a, n, m, P)
    k = min(m, n)
    scheduled = alloc.channel >= 0
    assert (scheduled.sum(-1) == k).all()
    for row, a_row in zip(alloc.channel, a):
        assert sorted(row[row >= 0]) == list(range(k))
        top = np.argsort(-a_row, kind="stable")[:k]
        np.testing.assert_array_equal(row[top], np.arange(k))  # channel order = rank
    np.testing.assert_array_equal(alloc.power, np.where(scheduled, P, 0.0))


def test_oma_ties_lower_index():
    alloc = to_allocation(1, np.zeros(4), 4, 2, P)
    np.testing.assert_array_equal(alloc.channel, [0, 1, -1, -1])


def test_sic_proposed_hand_worked():
    # M = 5 -> b = 3 bits. Codes: 101 = 5 -> channel 4; 000 -> none; 111 = 7 > M -> none;
    # 001 -> channel 0.
    assert channel_bits(5) == 3 and virtual_dim(2, 4, 5) == 16
    a = np.array([[0.3, -1, 0.1, 1.0],  [-0.2, -0.5, -3, 0.0],
                  [1, 1, 1, 0.5], [-1, -1, 2, -1]]).ravel()
    alloc = to_allocation(2, a, 4, 5, P)
    np.testing.assert_array_equal(alloc.channel, [4, -1, -1, 0])
    np.testing.assert_allclose(alloc.power, [P, 0, 0, 0])


def test_sic_naive_levels():
    # level = min(M, floor((a+1)/2 (M+1))); M = 3: a=-1 -> 0 (none), a=0 -> 2 -> channel 1,
    # a=1 -> min(3, 4) = 3 -> channel 2.
    a = np.array([[-1, 0.0], [0.0, 1.0], [1.0, -0.5]]).ravel()
    alloc = to_allocation(2, a, 3, 3, P, mapping="naive")
    np.testing.assert_array_equal(alloc.channel, [-1, 1, 2])
    np.testing.assert_allclose(alloc.power, [0, P, P * 0.25])


def test_irc_power_budget_and_silence():
    rng = np.random.default_rng(1)
    n, m = 7, 4
    a = rng.normal(size=(500, n * (m + 1))) * 2
    power = to_allocation(3, a, n, m, P).power
    assert power.shape == (500, n, m)
    assert (power >= 0).all() and (power.sum(-1) <= P * (1 + 1e-12)).all()
    silent = np.full(m + 1, -1.0)
    silent[-1] = 1.0  # full budget, but every weight zero
    assert (to_allocation(3, silent, 1, m, P).power == 0).all()
    half = np.array([1.0, 0.0, -1.0, -1.0, 0.0])  # weights 1, 0.5, 0, 0; total P/2
    np.testing.assert_allclose(to_allocation(3, half, 1, m, P).power[0],
                               [P / 3, P / 6, 0, 0])


def test_bad_action_named():
    with pytest.raises(ValueError, match="action"):
        to_allocation(3, np.zeros(5), 2, 2, P)
    with pytest.raises(ValueError, match="scenario"):
        to_allocation(4, np.zeros(5), 2, 2, P)
    with pytest.raises(ValueError, match="mapping"):
        to_allocation(1, np.zeros(2), 2, 2, P, mapping="naive")


# ---- the project's mappings and the exact inverses --------------------------------------

from core.mapping import (MAPPING_SCENARIOS, MAPPINGS, PRIORITY_SCALE, Allocation,  # noqa: E402
                          to_virtual)
from core.policies import make_policy  # noqa: E402
from core.spec import generate  # noqa: E402


def _same(a, b, scenario):
    """Allocations equal up to float rounding (a zero-power sensor counts as unscheduled)."""
    np.testing.assert_allclose(a.power, b.power, rtol=1e-12, atol=0)
    if scenario != 3:
        np.testing.assert_array_equal(np.where(a.power > 0, a.channel, -1),
                                      np.where(b.power > 0, b.channel, -1))


def test_assign_hand_worked():
    # 3 sensors, 2 channels: the best total is s0->c1 (0.9) + s2->c0 (0.8) = 1.7.
    score = np.array([[0.5, 0.9], [0.1, 0.2], [0.8, 0.7]]).ravel()
    alloc = to_allocation(1, score, 3, 2, P, mapping="assign")
    np.testing.assert_array_equal(alloc.channel, [1, -1, 0])
    np.testing.assert_allclose(alloc.power, [P, 0, P])


@pytest.fixture(scope="module")
def system():
    return generate(6, 3, seed=2)


def _states(spec, rng, b=40):
    aoi = rng.integers(1, 9, (b, spec.n_sensors))
    csi = spec.gain_levels_array[rng.integers(0, spec.gain_levels_array.size,
                                              (b, spec.n_sensors, spec.n_channels))]
    return aoi, csi


@pytest.mark.parametrize("scenario,mapping", [(s, mp) for mp in MAPPINGS if mp not in ("choice", "value")
                                              for s in MAPPING_SCENARIOS[mp]])
def test_inverse_round_trip(system, scenario, mapping):
    """to_virtual then to_allocation gives back the allocation: for random allocations of the
    paper's mappings (from random virtual actions) and for every baseline's allocations."""
    rng = np.random.default_rng(scenario)
    n, m, radio = system.n_sensors, system.n_channels, system.radio
    aoi, csi = _states(system, rng)
    allocations = []
    if mapping not in ("assign", "pack"):
        d = virtual_dim(scenario, n, m, mapping)
        allocations.append(to_allocation(scenario, rng.normal(size=(40, d)) * 2, n, m,
                                         radio.p_max_w, mapping))
    for name in ("greedy", "round_robin") if scenario == 1 else ("greedy", "persistent"):
        allocations.append(make_policy(name, system, scenario)(aoi, csi, rng.integers(0, 9, 40)))
    weight = make_policy("greedy", system, scenario).urgency(aoi)
    for alloc in allocations:
        v = to_virtual(scenario, alloc, n, m, radio.p_max_w, mapping, weight=weight, csi=csi,
                       radio=radio)
        assert v.shape == (40, virtual_dim(scenario, n, m, mapping))
        back = to_allocation(scenario, v, n, m, radio.p_max_w, mapping, csi=csi, radio=radio)
        _same(back, alloc, scenario)


def test_inverse_rejects_what_a_mapping_cannot_make():
    with pytest.raises(ValueError, match="allocation"):  # S1 schedules exactly min(M, N)
        to_virtual(1, Allocation(np.array([1, -1, -1]), np.array([P, 0, 0])), 3, 2, P)
    with pytest.raises(ValueError, match="allocation"):  # sort uses channels 0..k-1 only
        to_virtual(1, Allocation(np.array([2, 0, -1]), np.array([P, P, 0])), 3, 2, P)
    with pytest.raises(ValueError, match="weight"):
        to_virtual(2, Allocation(np.array([0, -1]), np.array([P, 0])), 2, 2, P, "pack")


@pytest.mark.parametrize("scenario", [2, 3])
def test_pack_with_urgency_priorities_is_the_greedy(system, scenario):
    """The 'pack' mapping with priorities = relative log urgency / 100, full power and every
    channel allowed is the Scenario-2/3 greedy, for any scale of the urgencies."""
    rng = np.random.default_rng(7)
    n, m, radio = system.n_sensors, system.n_channels, system.radio
    aoi, csi = _states(system, rng)
    greedy = make_policy("greedy", system, scenario)
    log_w = np.log(greedy.urgency(aoi))
    a = np.concatenate([((log_w - log_w.mean(-1, keepdims=True)) / PRIORITY_SCALE)[..., None],
                        np.ones((40, n, 1 + m))], -1).reshape(40, -1)
    got = to_allocation(scenario, a, n, m, radio.p_max_w, "pack", csi=csi, radio=radio)
    _same(got, greedy(aoi, csi), scenario)
    if scenario == 3:
        assert ((got.power > 0).sum(-1) <= 1).all()


def test_pack_needs_csi():
    with pytest.raises(ValueError, match="csi"):
        to_allocation(2, np.zeros(8), 2, 2, P, "pack")


@pytest.mark.parametrize("scenario", [2, 3])
def test_pack_and_greedy_failure_is_the_decoders(system, scenario):
    """The failure probabilities that 'pack' and the S2/S3 greedy attach to their allocation
    (computed while planning) are exactly core.access.decode's on it, batched or one by one."""
    from core.access import decode

    rng = np.random.default_rng(scenario + 10)
    n, m, radio = system.n_sensors, system.n_channels, system.radio
    aoi, csi = _states(system, rng)
    action = rng.normal(size=(40, virtual_dim(scenario, n, m, "pack")))
    for alloc, one in (
            (to_allocation(scenario, action, n, m, radio.p_max_w, "pack", csi=csi, radio=radio),
             lambda i: to_allocation(scenario, action[i], n, m, radio.p_max_w, "pack",
                                     csi=csi[i], radio=radio)),
            (make_policy("greedy", system, scenario)(aoi, csi),
             lambda i: make_policy("greedy", system, scenario)(aoi[i:i + 1], csi[i:i + 1]))):
        np.testing.assert_array_equal(alloc.failure,
                                      decode(scenario, csi, alloc, radio).failure())
        for i in range(0, 40, 7):
            single = one(i)
            np.testing.assert_array_equal(single.failure.reshape(n), alloc.failure[i])
            gains = csi[i].reshape(*single.failure.shape[:-1], n, m)
            np.testing.assert_array_equal(single.failure,
                                          decode(scenario, gains, single, radio).failure())
