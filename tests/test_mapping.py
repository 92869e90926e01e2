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
