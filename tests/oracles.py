"""Slow loop versions of the physics, written straight from DESIGN: the tests' oracles."""

from __future__ import annotations

import mpmath
import numpy as np

from core.bler import block_error_rate


def sic_failure_loop(gains, channel, power, noise, blocklength=200, rate=2.0):
    """Scenario 2 for one slot: gains (N, M), channel (N,), power (N,) -> failure (N,)."""
    n = len(channel)
    fail = np.ones(n)
    for m in range(gains.shape[1]):
        users = [i for i in range(n) if channel[i] == m and power[i] * gains[i, m] > 0]
        # decreasing received power, ties: lower index first
        users.sort(key=lambda i: (-power[i] * gains[i, m], i))
        ok = 1.0
        for k, i in enumerate(users):
            interference = sum(power[j] * gains[j, m] for j in users[k + 1:])
            sinr = power[i] * gains[i, m] / (interference + noise)
            ok *= 1.0 - block_error_rate(sinr, blocklength, rate)
            fail[i] = 1.0 - ok
    return fail


def _sinr_float(h, i, others, noise):
    r = noise * np.eye(h.shape[1]) + sum(np.outer(h[j], h[j]) for j in others)
    return h[i] @ np.linalg.solve(r, h[i])


def _sinr_exact(h, i, others, noise):
    """The same SINR in 80-digit arithmetic (mpmath): right at any gain, however ill-posed."""
    with mpmath.workdps(80):
        hm = [mpmath.matrix([mpmath.sqrt(mpmath.mpf(x)) for x in row]) for row in h]
        r = noise * mpmath.eye(h.shape[1])
        for j in others:
            r += hm[j] * hm[j].T
        return float((hm[i].T * mpmath.lu_solve(r, hm[i]))[0])


def irc_sic_failure_loop(gains, power, noise, blocklength=200, rate=2.0, exact=False):
    """Scenario 3 for one slot with a fresh inverse per sensor per round: -> failure (N,).

    ``exact``: solve in 80-digit arithmetic (slow; for gains where float64 cannot).
    """
    n, m = gains.shape
    h = power * gains if exact else np.sqrt(power * gains)  # exact: sqrt taken in mpmath
    remaining = [i for i in range(n) if np.any(h[i] > 0)]
    sinr_of = _sinr_exact if exact else _sinr_float
    fail = np.ones(n)
    ok = 1.0
    while remaining:
        best, best_sinr = None, -1.0
        for i in remaining:
            sinr = sinr_of(h, i, [j for j in remaining if j != i], noise)
            if sinr > best_sinr:  # strict: the lower index wins ties
                best, best_sinr = i, sinr
        ok *= 1.0 - block_error_rate(best_sinr, blocklength, rate)
        fail[best] = 1.0 - ok
        remaining.remove(best)
    return fail
