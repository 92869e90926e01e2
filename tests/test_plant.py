"""core.plant: the steady-state Kalman covariance and the cost table, against their definitions."""

import threading

import numpy as np
import pytest

from core.plant import HUGE_COST, CostTable, steady_state_covariance, steady_state_filter
from core.spec import generate


def _plants():
    """The generated (4, 2) system plus a 3-state plant with a 1-dim measurement (mixed sizes)."""
    plants = list(generate(4, 2, seed=0).plant_matrices())
    A = np.array([[1.05, 0.3, 0.0], [0.0, 0.95, 0.2], [0.1, 0.0, 1.1]])
    C = np.array([[1.0, 0.5, 0.0]])
    W = np.diag([0.5, 1.0, 0.2])
    V = np.array([[0.3]])
    return plants + [(A, C, W, V)]


@pytest.mark.parametrize("i", range(5))
def test_p_bar_satisfies_the_filtering_dare(i):
    """P = f(P_bar) solves P = A P A^T - A P C^T (C P C^T + V)^-1 C P A^T + W, and P_bar is
    the posterior of that prior."""
    A, C, W, V = (np.atleast_2d(np.asarray(x, dtype=float)) for x in _plants()[i])
    p_bar = steady_state_covariance(A, C, W, V)
    prior = A @ p_bar @ A.T + W
    s_inv = np.linalg.inv(C @ prior @ C.T + V)
    residual = A @ prior @ A.T - A @ prior @ C.T @ s_inv @ C @ prior @ A.T + W - prior
    assert np.abs(residual).max() <= 1e-9 * np.abs(prior).max()
    posterior = prior - prior @ C.T @ s_inv @ C @ prior
    np.testing.assert_allclose(p_bar, posterior, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(p_bar, p_bar.T)
    assert np.linalg.eigvalsh(p_bar).min() > 0


def test_cost_table_matches_a_plain_loop_of_f_tau():
    plants = _plants()
    costs = CostTable(plants, tau_max=4)
    tau_max = 40
    got = costs(np.broadcast_to(np.arange(tau_max + 1)[:, None], (tau_max + 1, len(plants))))
    for n, (A, C, W, V) in enumerate(plants):
        A, W = np.asarray(A, dtype=float), np.asarray(W, dtype=float)
        x = steady_state_covariance(A, C, W, V)
        for tau in range(tau_max + 1):
            assert got[tau, n] == pytest.approx(np.trace(x), rel=1e-12), (n, tau)
            x = A @ x @ A.T + W


def test_cost_table_rejects_a_negative_aoi_naming_it():
    costs = CostTable(_plants(), tau_max=8)
    with pytest.raises(ValueError, match=r"^aoi: must be >= 0, got -1"):
        costs(np.array([1, 2, -1, 0, 3]))
    with pytest.raises(ValueError, match="aoi"):
        costs.expected_next(np.array([1, 2, -2, 0, 3]), np.zeros(5))


def test_expected_next_is_the_mean_of_the_two_outcomes():
    costs = CostTable(_plants())
    rng = np.random.default_rng(0)
    aoi = rng.integers(0, 30, (6, 5))
    q = rng.uniform(0, 1, (6, 5))
    q[0] = 0.0
    q[1] = 1.0
    want = np.array([sum((1 - q[b, n]) * costs.table[n, 1] + q[b, n] * costs.table[n, aoi[b, n] + 1]
                         for n in range(5)) for b in range(6)])
    np.testing.assert_allclose(costs.expected_next(aoi, q), want, rtol=1e-12)
    np.testing.assert_allclose(costs.urgency(aoi), costs(aoi + 1) - costs(np.ones_like(aoi)))


def test_a_certain_delivery_costs_j1_even_where_the_failure_cost_overflowed():
    costs = CostTable(_plants())
    aoi = np.full(5, 20_000)  # rho^(2 tau) overflows: J(tau + 1) is inf (or the largest float)
    assert (costs(aoi + 1) > 1e300).all()
    assert costs.expected_next(aoi, np.zeros(5)) == pytest.approx(costs.floor(), rel=1e-12)
    assert costs.expected_next(aoi, np.full(5, 0.5)) == np.inf


def test_growth_is_thread_safe_and_doubles():
    plants = _plants()
    reference = CostTable(plants, tau_max=8192).table  # beyond any doubling below
    costs = CostTable(plants, tau_max=2)
    assert costs.covers(2) and not costs.covers(3)
    costs.reserve(3)
    assert costs.table.shape[1] == 5  # doubled: tau = 0..4
    shared = CostTable(plants, tau_max=2)
    errors = []

    def look(top):
        try:
            for tau in range(1, top, 97):
                got = shared(np.full(len(plants), tau))
                np.testing.assert_array_equal(got, reference[:, tau])
        except Exception as exc:  # collected: an assertion in a thread would be lost
            errors.append(exc)

    threads = [threading.Thread(target=look, args=(3000 - 13 * i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert 3000 <= shared.table.shape[1] <= reference.shape[1]
    np.testing.assert_array_equal(shared.table, reference[:, : shared.table.shape[1]])


@pytest.mark.parametrize("i", range(5))
def test_steady_state_gain_keeps_the_posterior_at_p_bar(i):
    """With the steady-state K, one predict-update step maps P_bar to itself:
    (I - K C) f(P_bar) (I - K C)^T + K V K^T = P_bar (Joseph form, any gain-consistent K)."""
    A, C, W, V = (np.atleast_2d(np.asarray(x, dtype=float)) for x in _plants()[i])
    p_bar, k = steady_state_filter(A, C, W, V)
    prior = A @ p_bar @ A.T + W
    ikc = np.eye(len(A)) - k @ C
    np.testing.assert_allclose(ikc @ prior @ ikc.T + k @ V @ k.T, p_bar, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(k, prior @ C.T @ np.linalg.inv(C @ prior @ C.T + V), rtol=1e-9)


def test_log_cost_is_the_log_of_the_table_and_stays_finite_beyond_it():
    costs = CostTable(_plants(), tau_max=8)
    aoi = np.array([[0, 1, 5, 100, 300], [3000, 10_000, 2, 7000, 9]])
    log_j = costs.log_cost(aoi)
    direct = costs(aoi)
    finite = direct < HUGE_COST
    assert not finite.all()  # the unstable plants overflow at these ages
    np.testing.assert_allclose(log_j[finite], np.log(direct[finite]), rtol=1e-10)
    assert np.isfinite(log_j).all()
    # log J grows like 2 tau log rho (rho the spectral radius of A) at large tau
    rho = np.array([np.abs(np.linalg.eigvals(p[0])).max() for p in _plants()])
    rise = np.diff(costs.log_cost(np.array([[5000] * 5, [10_000] * 5])), axis=0)[0] / 5000
    np.testing.assert_allclose(rise, 2 * np.log(rho), atol=1e-3)


def test_weights_keep_the_order_and_ratios_of_the_urgencies():
    costs = CostTable(_plants())
    small = np.array([[1, 4, 9, 2, 3]])
    np.testing.assert_array_equal(costs.weights(small), costs.urgency(small))  # bit for bit
    huge = np.array([[1, 2000, 3000, 5, 10_000], [10_000] * 5])
    assert not (costs.urgency(huge) < HUGE_COST).all()
    w = costs.weights(huge)
    assert np.isfinite(w).all() and (w >= 0).all()
    np.testing.assert_array_equal(w.max(-1), [1.0, 1.0])
    # the order is that of log J(tau + 1) - J(1), computed without overflow
    log_u = costs.log_cost(huge + 1)
    for row, lu in zip(w, log_u):
        big = row > 1e-300
        assert list(np.argsort(-row[big], kind="stable")) == list(np.argsort(-lu[big], kind="stable"))
        np.testing.assert_allclose(np.log(row[big]), lu[big] - lu.max(), atol=1e-9)
