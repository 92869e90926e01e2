"""Slow loop versions of the physics, written straight from DESIGN: the tests' oracles."""

from __future__ import annotations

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


def irc_sic_failure_loop(gains, power, noise, blocklength=200, rate=2.0):
    """Scenario 3 for one slot with a fresh inverse per sensor per round: -> failure (N,)."""
    n, m = gains.shape
    h = np.sqrt(power * gains)
    remaining = [i for i in range(n) if np.any(h[i] > 0)]
    fail = np.ones(n)
    ok = 1.0
    while remaining:
        best, best_sinr = None, -1.0
        for i in remaining:
            r = noise * np.eye(m) + sum(np.outer(h[j], h[j]) for j in remaining if j != i)
            sinr = h[i] @ np.linalg.solve(r, h[i])
            if sinr > best_sinr:  # strict: the lower index wins ties
                best, best_sinr = i, sinr
        ok *= 1.0 - block_error_rate(best_sinr, blocklength, rate)
        fail[best] = 1.0 - ok
        remaining.remove(best)
    return fail
