"""Slow loop versions of the physics, written straight from DESIGN: the tests' oracles."""

from __future__ import annotations

import mpmath
import numpy as np

from core.access import sic_decoding
from core.bler import block_error_rate
from core.packing import TIE as PACK_TIE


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


def pack_v1(weight, csi, power_levels, radio, allowed=None):
    """core.packing.pack as it was before its candidate groups were built in sensor order
    (the exact oracle of the faster one: same arithmetic, so the same bits). Arguments and
    returns as :func:`core.packing.pack`."""
    weight = np.asarray(weight, dtype=np.float64)
    csi = np.asarray(csi, dtype=np.float64)
    levels = np.asarray(power_levels, dtype=np.float64)
    b, n, m = csi.shape
    n_levels = levels.shape[-1]
    rows = np.arange(b)
    members = np.full((b, m, n), n)  # sensor ids per channel group, n = empty
    received = np.zeros((b, m, n))  # their received powers, watts
    count = np.zeros((b, m), dtype=np.int64)
    value = np.zeros((b, m))  # sum_k (1 - f_k) w_k of each group
    channel = np.full((b, n), -1, dtype=np.int64)
    power = np.zeros((b, n))
    weight_of = np.concatenate([weight, np.zeros((b, 1))], axis=1)  # id n weighs 0
    for sensor in np.argsort(-weight, axis=-1, kind="stable").T:  # (B,) j-th heaviest
        k = int(count.max()) + 1
        # candidate groups (channel, level), channel-major: (B, M, L, k)
        shape = (b, m, n_levels, k - 1)
        ids = np.concatenate([np.broadcast_to(members[:, :, None, : k - 1], shape),
                              np.broadcast_to(sensor[:, None, None, None], (*shape[:3], 1))], -1)
        new_rx = csi[rows, sensor][:, :, None] * levels[rows, sensor][:, None, :]  # (B, M, L)
        rx = np.concatenate([np.broadcast_to(received[:, :, None, : k - 1], shape),
                             new_rx[..., None]], -1)
        by_id = np.argsort(ids, axis=-1, kind="stable")  # sensor order: the decoder's tie rule
        ids, rx = np.take_along_axis(ids, by_id, -1), np.take_along_axis(rx, by_id, -1)
        failure = sic_decoding(np.ones((*rx.shape, 1)), np.zeros(rx.shape, dtype=np.int64), rx,
                               radio.noise_w, radio.blocklength, radio.rate).failure()
        w = np.take_along_axis(weight_of, ids.reshape(b, -1), 1).reshape(ids.shape)
        rise = ((1.0 - failure) * w).sum(-1) - value[:, :, None]  # (B, M, L)
        if allowed is not None:
            rise = np.where(np.asarray(allowed)[rows, sensor][:, :, None], rise, -np.inf)
        # Near-ties (rounding in the group sums) go to the first candidate, whatever the
        # scale of the weights: the packing depends only on their order and ratios.
        flat = rise.reshape(b, m * n_levels)
        top = flat.max(-1, keepdims=True)
        best = np.argmax(flat >= top - PACK_TIE * weight[rows, sensor][:, None], axis=-1)
        c, lvl = np.divmod(best, n_levels)
        take = np.flatnonzero(rise[rows, c, lvl] > 0)
        if take.size == 0:
            continue
        c, lvl, s_ = c[take], lvl[take], sensor[take]
        slot = count[take, c]
        members[take, c, slot] = s_
        received[take, c, slot] = new_rx[take, c, lvl]
        count[take, c] += 1
        value[take, c] += rise[take, c, lvl]
        channel[take, s_] = c
        power[take, s_] = levels[take, s_, lvl]
    return channel, power


def plan_v1(scenario, weight, csi, cap, radio, allowed=None, levels=4):
    """core.packing.plan as it was before it decoded both plans in one call (with
    :func:`pack_v1`): the exact oracle of the faster one."""
    from core.packing import assign, expected_delivery

    weight, csi = np.asarray(weight, dtype=np.float64), np.asarray(csi, dtype=np.float64)
    cap = np.broadcast_to(np.asarray(cap, dtype=np.float64), weight.shape)
    tried = cap[..., None] / 2.0 ** np.arange(levels)
    channel, power = pack_v1(weight, csi, tried, radio, allowed)
    oma = assign(weight, csi, cap, radio, allowed)
    oma_power = np.where(oma >= 0, cap, 0.0)
    packed_value = expected_delivery(scenario, weight, csi, channel, power, radio)
    use_oma = (expected_delivery(scenario, weight, csi, oma, oma_power, radio)
               > packed_value + PACK_TIE * np.abs(packed_value))
    return (np.where(use_oma[:, None], oma, channel),
            np.where(use_oma[:, None], oma_power, power))
