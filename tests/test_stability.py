"""Proposition 1: lambda_n against brute force on the full product chain, closed forms, verdicts."""

from __future__ import annotations

import functools
import itertools
import json

import numpy as np
import pytest

from core.bler import block_error_rate
from core.spec import Channel, Plant, Radio, SystemSpec, generate
from core.stability import (StabilityReport, _group_factors, _kron_matvec, channel_lambdas,
                            format_report, level_error_probabilities, product_bounds,
                            stability_report)

RADIO = Radio()
SNR_PER_GAIN = RADIO.p_max_w / RADIO.noise_w  # ~2e8
# psi ~ 0.99, 0.023, 7e-122: levels 0 and 1 kept, level 2 neglected (restriction non-trivial).
GAINS_RESTRICTED = [1.2e-8, 1.8e-8, 1e-7]
# psi ~ 0.99, 0.51, 7e-4: every level kept (method "exact").
GAINS_ALL_KEPT = [1.2e-8, 1.5e-8, 2e-8]


def make_spec(transitions, gains, rhos=None, radio=RADIO) -> SystemSpec:
    """Spec with the given (N, M, H, H) transitions; A_n = diag(rho_n, 0.5), C = W = V = I."""
    transitions = np.asarray(transitions, dtype=np.float64)
    n = transitions.shape[0]
    rhos = [1.1] * n if rhos is None else rhos
    eye = np.eye(2).tolist()
    plants = [Plant(A=np.diag([r, 0.5]).tolist(), C=eye, W=eye, V=eye) for r in rhos]
    return SystemSpec(radio=radio, channel=Channel(gain_levels=list(gains),
                                                   transitions=transitions.tolist()),
                      plants=plants)


def random_transitions(rng, n, m, h):
    return rng.dirichlet(np.ones(h), size=(n, m, h))


def brute_force_lambda(trans_n, gains, radio=RADIO) -> float:
    """rho(diag(psi) M_n) on the full H^M product chain, straight from the paper."""
    m, h, _ = trans_n.shape
    big = functools.reduce(np.kron, trans_n)  # (H^M, H^M), channel 0 most significant
    states = np.array(list(itertools.product(range(h), repeat=m)))  # same mixed radix
    best_gain = np.asarray(gains)[states].max(axis=1)
    psi = block_error_rate(best_gain * radio.p_max_w / radio.noise_w, radio.blocklength,
                           radio.rate)
    return float(np.max(np.abs(np.linalg.eigvals(np.diag(psi) @ big))))


@pytest.mark.parametrize("m", [2, 3])
@pytest.mark.parametrize("gains, exact", [(GAINS_RESTRICTED, False), (GAINS_ALL_KEPT, True)])
def test_lambda_matches_brute_force(m, gains, exact):
    rng = np.random.default_rng(100 + m)
    trans = random_transitions(rng, 3, m, 3)
    spec = make_spec(trans, gains)
    report = stability_report(spec)
    want = [brute_force_lambda(t, gains) for t in trans]
    np.testing.assert_allclose(report.lam, want, rtol=1e-10, atol=1e-300)
    if exact:
        assert report.method == "exact"
        assert report.states_kept == 3**m
    else:
        assert report.method == f"restricted to {2**m} states with psi > 1e-12"
        assert report.states_kept == 2**m
    # and the power iteration (forced) agrees with the dense eigenvalues
    power = stability_report(spec, dense_max_states=0)
    assert power.converged
    np.testing.assert_allclose(power.lam, want, rtol=1e-10)
    assert all(lo <= w * (1 + 1e-9) and w <= hi * (1 + 1e-9)
               for lo, w, hi in zip(power.lam_lower, want, power.lam_upper))


def test_power_iteration_matches_dense_on_many_states():
    # M = 8 channels with 2 kept levels each: 256 states (dense up to 512 by default).
    rng = np.random.default_rng(7)
    trans = random_transitions(rng, 2, 8, 3)
    spec = make_spec(trans, GAINS_RESTRICTED)
    dense = stability_report(spec)
    power = stability_report(spec, dense_max_states=255)
    assert dense.states_kept == power.states_kept == 256
    assert "dense" in dense.solver and "power iteration" in power.solver
    assert power.converged and all(i > 0 for i in power.iterations)
    np.testing.assert_allclose(power.lam, dense.lam, rtol=1e-10)


def test_kron_matvec_matches_np_kron():
    rng = np.random.default_rng(3)
    for m, k in [(1, 4), (2, 3), (4, 2), (3, 5)]:
        blocks = rng.random((m, k, k))
        x = rng.random(k**m)
        want = functools.reduce(np.kron, blocks) @ x
        np.testing.assert_allclose(_kron_matvec(blocks, x), want, rtol=1e-13)
        for max_block in (1, 4, 9, 32):  # merged factors of mixed sizes, same product
            groups = _group_factors(blocks, max_block)
            assert all(g.shape[0] <= max(max_block, k) for g in groups)
            np.testing.assert_allclose(_kron_matvec(groups, x), want, rtol=1e-13)
    # many factors
    blocks = rng.random((9, 2, 2))
    x = rng.random(2**9)
    np.testing.assert_allclose(_kron_matvec(blocks, x), functools.reduce(np.kron, blocks) @ x,
                               rtol=1e-12)


def test_single_channel_two_levels_closed_form():
    # M = 1, H = 2: lambda = rho(diag(psi) P) with P = [[a, 1-a], [b, 1-b]]:
    # tr = psi0 a + psi1 (1-b), det = psi0 psi1 (a - b), lambda = (tr + sqrt(tr^2 - 4 det))/2.
    a, b = 0.7, 0.2
    gains = [1.2e-8, 1.5e-8]
    psi0, psi1 = block_error_rate(np.array(gains) * SNR_PER_GAIN)
    tr, det = psi0 * a + psi1 * (1 - b), psi0 * psi1 * (a - b)
    want = (tr + np.sqrt(tr**2 - 4 * det)) / 2
    spec = make_spec([[[[a, 1 - a], [b, 1 - b]]]], gains, rhos=[1.2])
    for dense_max in (512, 0):
        report = stability_report(spec, dense_max_states=dense_max)
        assert report.method == "exact" and report.states_kept == 2
        assert report.lam[0] == pytest.approx(want, rel=1e-12)
    assert report.rho[0] == pytest.approx(1.2)
    assert report.sufficient_value == pytest.approx(1.44 * want, rel=1e-12)
    assert report.necessary_per_sensor[0] == pytest.approx(1.44 * want, rel=1e-12)


def test_periodic_channel_converges_with_the_shift():
    # A channel that alternates deterministically: diag(psi) P has eigenvalues
    # +-sqrt(psi0 psi1) (period 2); the plain power iteration would oscillate forever.
    gains = [1.2e-8, 1.5e-8]
    psi0, psi1 = block_error_rate(np.array(gains) * SNR_PER_GAIN)
    swap = [[0.0, 1.0], [1.0, 0.0]]
    spec = make_spec([[swap]], gains)
    report = stability_report(spec, dense_max_states=0)
    assert report.converged
    assert report.lam[0] == pytest.approx(np.sqrt(psi0 * psi1), rel=1e-11)
    # M = 2: two 2-cycles on the product chain, (00)<->(11) and (01)<->(10).
    spec2 = make_spec([[swap, swap]], gains)
    report2 = stability_report(spec2, dense_max_states=0)
    assert report2.lam[0] == pytest.approx(max(np.sqrt(psi0 * psi1), psi1), rel=1e-11)
    assert report2.lam[0] == pytest.approx(brute_force_lambda(np.array([swap, swap]), gains),
                                           rel=1e-11)


def test_reducible_chain_reports_bounds_and_upper_value():
    # Level 1 is absorbing: B = [[psi0 a, psi0 (1-a)], [0, psi1]], rho = max(psi0 a, psi1).
    # With psi0 a > psi1 the Perron vector is (1, 0): the CW lower bound stays at psi1.
    gains = [1.2e-8, 1.5e-8]
    psi0, psi1 = block_error_rate(np.array(gains) * SNR_PER_GAIN)
    a = 0.9
    assert psi0 * a > psi1
    spec = make_spec([[[[a, 1 - a], [0.0, 1.0]]]], gains)
    report = stability_report(spec, dense_max_states=0, max_iter=300)
    want = psi0 * a
    assert not report.converged and "NOT converged" in report.solver
    assert report.lam_lower[0] <= want <= report.lam_upper[0] * (1 + 1e-12)
    assert report.lam[0] == pytest.approx(want, rel=1e-10)  # the upper bound has converged
    assert "warning" in format_report(report)
    assert stability_report(spec).lam[0] == pytest.approx(want, rel=1e-12)  # dense


def test_unstable_system_fails_the_necessary_condition():
    # Fast plant (rho = 3) over a channel that is almost never good enough and sticky.
    gains = [1e-9, 1.2e-8]  # psi ~ 1, 0.99
    trans = [[[[0.95, 0.05], [0.5, 0.5]]]]
    spec = make_spec(trans, gains, rhos=[3.0])
    report = stability_report(spec)
    assert report.lam[0] > 0.9
    assert report.necessary_value > 1 and not report.necessary
    assert report.sufficient_value > 1 and not report.sufficient
    assert "no policy can stabilise" in format_report(report)


def test_necessary_but_not_sufficient():
    # Sensor 0: fast plant, good channel; sensor 1: slow plant, bad channel. Each alone is fine
    # (necessary holds) but max rho^2 * max lambda pairs the worst of both (sufficient fails).
    gains = [1e-9, 1e-7]  # psi ~ 1, ~0
    good = [[0.1, 0.9], [0.1, 0.9]]
    bad = [[0.9, 0.1], [0.9, 0.1]]
    spec = make_spec([[good], [bad]], gains, rhos=[2.0, 1.01])
    report = stability_report(spec)
    np.testing.assert_allclose(report.lam, [0.1, 0.9], rtol=1e-5)
    assert report.necessary and not report.sufficient
    assert report.sufficient_value == pytest.approx(4.0 * max(report.lam), rel=1e-12)
    assert report.necessary_value == pytest.approx(max(report.necessary_per_sensor))


def test_generated_default_system_meets_the_sufficient_condition():
    spec = generate(10, 5, seed=0)
    report = stability_report(spec)
    assert report.sufficient and report.necessary
    assert report.sufficient_value < 1
    # Table II: only the lowest level (snr = 2) fails with psi > 1e-12, so one state is kept.
    assert report.method == "restricted to 1 states with psi > 1e-12"
    assert report.states_kept == 1
    psi = level_error_probabilities(spec.gain_levels_array, RADIO.p_max_w, RADIO.noise_w)
    np.testing.assert_allclose(report.lam, psi[0] * spec.transitions_array[:, :, 0, 0].prod(-1),
                               rtol=1e-12)
    assert all(1.0 <= r < 1.3 for r in report.rho)
    # JSON round trip (model cards, HTTP responses)
    again = StabilityReport.model_validate_json(report.model_dump_json())
    assert again == report
    json.loads(report.model_dump_json())
    text = format_report(report)
    assert "sufficient" in text and "necessary" in text and len(text.splitlines()) >= 10 + 8


def test_no_state_above_tolerance_gives_zero_lambda():
    spec = make_spec([[[[0.5, 0.5], [0.5, 0.5]]]], [1e-2, 1e-1])
    report = stability_report(spec)
    assert report.lam == [0.0] and report.states_kept == 0 and report.sufficient


def test_too_many_states_are_bounded_not_refused():
    # All 8 levels useless (psi ~ 1) on 8 channels: 8^8 = 16.7M states > MAX_STATES. Every P = J/8
    # (rank one), so lambda = (1/8^8) sum_i psi(max i) is known in closed form.
    gains = [1e-12 * (i + 1) for i in range(8)]
    trans = np.full((1, 8, 8, 8), 1 / 8)
    report = stability_report(make_spec(trans, gains))
    psi = np.array(report.psi_levels)
    at_most = np.arange(1, 9) ** 8.0  # states whose highest level is <= L
    lam = float(psi @ np.diff(at_most, prepend=0.0)) / 8**8
    assert report.lam_lower[0] <= lam * (1 + 1e-12) and lam <= report.lam_upper[0] * (1 + 1e-12)
    assert report.lam == report.lam_upper and "bounded" in report.method
    assert "product vectors" in report.solver


@pytest.mark.parametrize("m,k", [(1, 4), (2, 3), (3, 4), (5, 3)])
def test_product_bounds_bracket_the_exact_lambda(m, k):
    """Against the dense eigenvalues of diag(psi) kron(P_m) (the oracle), random blocks."""
    rng = np.random.default_rng(10 * m + k)
    blocks = rng.dirichlet(np.ones(k + 2), size=(6, m, k))[..., :k]  # substochastic (6, m, k, k)
    psi = np.sort(rng.uniform(1e-6, 1.0, k))[::-1]  # decreasing in the level, as eps is
    lower, upper = product_bounds(blocks, psi)
    grid = functools.reduce(np.maximum.outer, [np.arange(k)] * m).reshape(-1)
    for n in range(6):
        dense = psi[grid][:, None] * functools.reduce(np.kron, blocks[n])
        lam = np.max(np.abs(np.linalg.eigvals(dense)))
        assert lower[n] <= lam * (1 + 1e-10) and lam <= upper[n] * (1 + 1e-10)
        if m == 1:  # the Perron vector itself is among the product vectors tried
            assert lower[n] == pytest.approx(lam, rel=1e-9) == upper[n]


def test_channel_lambdas_bounds_above_max_states_agree_with_exact_below():
    rng = np.random.default_rng(3)
    trans = rng.dirichlet(np.ones(4), size=(3, 4, 4))
    psi = np.array([0.9, 0.3, 1e-3, 1e-6])
    exact = channel_lambdas(trans, psi)
    bounded = channel_lambdas(trans, psi, max_states=4**4 - 1)
    assert exact.exact and exact.states_kept == bounded.states_kept == 256
    assert (bounded.lower <= exact.lam * (1 + 1e-10)).all()
    assert (exact.lam <= bounded.upper * (1 + 1e-10)).all()
    np.testing.assert_array_equal(bounded.lam, bounded.upper)


@pytest.mark.parametrize("m, exact", [(8, True), (9, False), (11, False)])
def test_transition_channels_are_exact_up_to_8_channels_then_bounded(m, exact):
    """4^M kept states per sensor: the power iteration up to M = 8 (65,536 states), the
    product bounds above (docs/design.md says why)."""
    report = stability_report(generate(2, m, seed=0, gain_levels="transition"))
    assert report.states_kept == 4**m and ("bounded" in report.method) != exact


def test_transition_systems_generate_at_the_papers_scale():
    """(50,25) on transition channels: 4^25 kept states per sensor, bounded in seconds."""
    spec = generate(8, 25, seed=0, gain_levels="transition")
    report = stability_report(spec)
    assert report.sufficient and "bounded" in report.method
    assert max(report.rho) ** 2 * max(report.lam_upper) == pytest.approx(report.sufficient_value)


def test_channel_lambdas_uses_the_neglect_tolerance():
    # With tol above psi of level 1 the restriction drops it: lambda = psi0 P[0,0].
    trans = np.array([[[[0.6, 0.4], [0.3, 0.7]]]])
    psi = np.array([0.9, 1e-3])
    res = channel_lambdas(trans, psi, tol=1e-2)
    assert res.states_kept == 1 and not res.exact
    assert res.lam[0] == pytest.approx(0.9 * 0.6)
    res = channel_lambdas(trans, psi, tol=1e-12)
    assert res.exact and res.lam[0] == pytest.approx(
        np.max(np.abs(np.linalg.eigvals(np.diag(psi) @ trans[0, 0]))))
