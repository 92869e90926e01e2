"""Slow loop versions of the physics, written straight from DESIGN: the tests' oracles."""

from __future__ import annotations

import mpmath
import numpy as np

from core import access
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


def pack_v2(weight, csi, power_levels, radio, allowed=None):
    """core.packing.pack as numpy tensors over the batch, (B, M, L, k) candidates and their
    (k, k) decoder masks, before it was compiled (core.kernels.pack): the exact oracle of the
    compiled one (same arithmetic, so the same bits). Arguments and returns as
    :func:`core.packing.pack`."""
    weight = np.asarray(weight, dtype=np.float64)
    csi = np.asarray(csi, dtype=np.float64)
    levels = np.asarray(power_levels, dtype=np.float64)
    b, n, m = csi.shape
    n_levels = levels.shape[-1]
    rows = np.arange(b)
    members = np.full((b, m, n), n)  # sensor ids per channel group, ascending; n = empty
    received = np.zeros((b, m, n))  # their received powers, watts
    count = np.zeros((b, m), dtype=np.int64)
    value = np.zeros((b, m))  # sum_k (1 - f_k) w_k of each group
    channel = np.full((b, n), -1, dtype=np.int64)
    power = np.zeros((b, n))
    weight_of = np.concatenate([weight, np.zeros((b, 1))], axis=1)  # id n weighs 0
    allowed = None if allowed is None else np.asarray(allowed)
    slots = np.arange(n)
    grid_b, grid_c = rows[:, None, None], np.arange(m)[None, :, None]  # (B, M, k) indexing
    args = (radio.noise_w, radio.blocklength, radio.rate)
    for sensor in np.argsort(-weight, axis=-1, kind="stable").T:  # (B,) j-th heaviest
        k = int(count.max()) + 1
        idx = slots[:k]
        # Candidate groups (B, M, k): the group with the sensor at its place in id order.
        at = (members[:, :, : k - 1] < sensor[:, None, None]).sum(-1)[..., None]  # (B, M, 1)
        here = idx == at
        src = idx - (idx > at)  # slot i takes member i, or member i - 1 after the sensor
        ids = np.where(here, sensor[:, None, None], members[grid_b, grid_c, src])
        new_rx = csi[rows, sensor][:, :, None] * levels[rows, sensor][:, None, :]  # (B, M, L)
        rx = np.where(here[:, :, None, :], new_rx[..., None],
                      received[grid_b, grid_c, src][:, :, None, :])  # (B, M, L, k)
        failure = _group_failure(rx, *args)
        rise = ((1.0 - failure) * weight_of[grid_b, ids][:, :, None, :]).sum(-1)
        rise -= value[:, :, None]  # (B, M, L)
        if allowed is not None:
            rise = np.where(allowed[rows, sensor][:, :, None], rise, -np.inf)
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
        members[take, c, :k] = ids[take, c]
        received[take, c, :k] = rx[take, c, lvl]
        count[take, c] += 1
        value[take, c] += rise[take, c, lvl]
        channel[take, s_] = c
        power[take, s_] = levels[take, s_, lvl]
    return channel, power


def _group_failure(rx, noise, blocklength, rate):
    """Failure probabilities (..., k) of one channel's SIC group, received powers ``rx``
    (..., k) watts in sensor order (0 = empty): :func:`core.access.sic_decoding` on a single
    channel, with its arithmetic (the same sums in the same order, so the same bits)."""
    eye, lower = np.eye(rx.shape[-1], dtype=bool), np.tri(rx.shape[-1], k=-1, dtype=bool)
    sent = rx > 0
    rx_j, rx_n = rx[..., None, :], rx[..., :, None]
    # [n, j]: j is decoded before n (stronger; ties: lower index), or j is n.
    first = np.where(lower, rx_j >= rx_n, rx_j > rx_n) | eye
    sinr = rx / (np.where(first, 0.0, rx_j).sum(-1) + noise)  # the later ones interfere
    eps = block_error_rate(sinr, blocklength, rate)  # exactly 1 where empty (sinr 0)
    with np.errstate(divide="ignore"):
        log_ok = np.where(sent, np.log1p(-eps), 0.0)
    total = np.where(first, log_ok[..., None, :], 0.0).sum(-1)
    return np.where(sent, 0.0 - np.expm1(total), 1.0)


def plan_v1(scenario, weight, csi, cap, radio, allowed=None, levels=4):
    """core.packing.plan as it was before it decoded both plans in one call (with
    :func:`pack_v2`): the exact oracle of the faster one."""
    from core.packing import assign, expected_delivery

    weight, csi = np.asarray(weight, dtype=np.float64), np.asarray(csi, dtype=np.float64)
    cap = np.broadcast_to(np.asarray(cap, dtype=np.float64), weight.shape)
    tried = cap[..., None] / 2.0 ** np.arange(levels)
    channel, power = pack_v2(weight, csi, tried, radio, allowed)
    oma = assign(weight, csi, cap, radio, allowed)
    oma_power = np.where(oma >= 0, cap, 0.0)
    packed_value = expected_delivery(scenario, weight, csi, channel, power, radio)
    use_oma = (expected_delivery(scenario, weight, csi, oma, oma_power, radio)
               > packed_value + PACK_TIE * np.abs(packed_value))
    return (np.where(use_oma[:, None], oma, channel),
            np.where(use_oma[:, None], oma_power, power))


def _signal_times_inverse(h: np.ndarray, remaining: np.ndarray) -> np.ndarray:
    """``Y = H R^-1`` (B, N, M) with ``R = I + sum_{remaining i} h_i h_i^T`` (noise units)."""
    hr = np.where(remaining[..., None], h, 0.0)
    r = hr.transpose(0, 2, 1) @ hr  # batched BLAS, far faster than einsum here
    r[:, np.arange(h.shape[-1]), np.arange(h.shape[-1])] += 1.0
    return h @ np.linalg.inv(r)  # R is symmetric, so H R^-1 = (R^-1 H^T)^T


def _irc_sinr(h: np.ndarray, remaining: np.ndarray) -> np.ndarray:
    """IRC SINR (B, N) of every remaining signal against the other remaining ones and noise.

    ``h`` (B, N, M) in noise units, ``R = I + H_rem^T H_rem``, ``s_n = h_n^T R^-1 h_n`` and
    SINR ``s_n / (1 - s_n)`` (matrix inversion lemma). R's condition number is ~ gain * p /
    noise, 1e20 and more at the accepted gains, where inverting it fails or returns garbage.
    With the full SVD ``H_rem = U S V^T`` instead, ``s_n = sum_k U_nk^2 S_k^2 / (1 + S_k^2)``
    and, the rows of ``U`` being orthonormal, ``1 - s_n = sum_k U_nk^2 / (1 + S_k^2)`` (S
    padded with zeros): sums of positive terms, right for any gain.
    """
    hr = np.where(remaining[..., None], h, 0.0)
    u, sv, _ = np.linalg.svd(hr, full_matrices=True)
    # Singular values under the SVD's own error (numpy.linalg.matrix_rank's tolerance) are
    # zero: as computed, ~1e3 where the rank is 1 at S = 1e19, they would pass for signal.
    rtol = max(h.shape[1:]) * np.finfo(np.float64).eps
    sv = np.where(sv > rtol * sv[:, :1], sv, 0.0)
    s2 = np.zeros(u.shape[:2])
    s2[:, :sv.shape[-1]] = sv * sv
    w = u * u
    s = (w * (s2 / (1.0 + s2))[:, None, :]).sum(-1)
    one_minus_s = (w / (1.0 + s2)[:, None, :]).sum(-1)
    return np.where(remaining, s / np.maximum(one_minus_s, 1e-300), -np.inf)


def irc_sic_decoding_v1(gains, power, noise, blocklength=200, rate=2.0):
    """core.access.irc_sic_decoding as numpy rounds over the batch, before its rounds were
    compiled (core.kernels.irc_sic): the same rules, so the same order and, within rounding,
    the same step errors. Arguments and returns as core.access.irc_sic_decoding."""
    gains, _, power = access._check_shapes(gains, power=power)
    if power.shape != gains.shape:
        raise ValueError(f"power: expected shape {gains.shape}, got {power.shape}")
    batch = gains.shape[:-2]
    n_sensors, n_channels = gains.shape[-2:]
    # Noise units: R = I + H^T H.
    h = np.sqrt(power * gains / noise).reshape(-1, n_sensors, n_channels)
    b = h.shape[0]
    scheduled = (h > 0).any(-1)  # (B, N)
    remaining = scheduled.copy()
    step_eps = np.ones((b, n_sensors))
    order = np.full((b, n_sensors), access.UNSCHEDULED, dtype=np.int64)
    decoded = np.zeros(b, dtype=np.int64)  # steps taken so far in each row
    alive = np.ones(b, dtype=bool)  # the chain can still succeed
    well = n_channels + (h * h).sum((1, 2)) < access._INVERSE_BELOW  # trace of R
    y = np.zeros_like(h)
    growth = np.full(b, np.inf)  # error growth of Y since it was last rebuilt
    rows = np.arange(b)
    all_well = bool(well.all())  # then no row takes the SVD path (the usual case)
    while True:
        active = alive & remaining.any(-1)
        if not active.any():
            break
        stale = active & well & (growth > access._REFRESH_ABOVE)
        if stale.any():
            y[stale] = _signal_times_inverse(h[stale], remaining[stale])
            growth[stale] = 1.0
        s = (y * h).sum(-1)
        sinr = np.where(remaining, s / np.maximum(1.0 - s, 1e-300), -np.inf)
        if not all_well:
            ill = active & ~well
            if ill.any():
                sinr[ill] = _irc_sinr(h[ill], remaining[ill])
        eps = block_error_rate(np.maximum(sinr, 0.0), blocklength, rate)
        sure = remaining & (eps < access._SURE) & active[:, None]
        block = sure.any(-1)
        single = active
        if block.any():
            # Block rounds: every sure signal at once, by decreasing SINR (ties: lower index).
            rank = np.argsort(np.argsort(-np.where(sure, sinr, -np.inf), axis=-1,
                                         kind="stable"), axis=-1, kind="stable")
            order = np.where(sure, decoded[:, None] + rank, order)
            step_eps = np.where(sure, eps, step_eps)
            decoded += sure.sum(-1)
            remaining &= ~sure
            growth[block] = np.inf
            single = active & ~block
            if not single.any():
                continue
        # Uncertain rounds: the single strongest signal (first of the near-maxima), then a
        # rank-one downdate where Y is kept.
        near = sinr >= sinr.max(-1, keepdims=True) * (1.0 - access._TIE)
        r, p = rows[single], np.argmax(near, axis=-1)[single]
        step_eps[r, p] = eps[r, p]
        order[r, p] = decoded[r]
        decoded[r] += 1
        remaining[r, p] = False
        alive[r] &= eps[r, p] < 1.0  # after a sure failure nothing more is delivered
        if not all_well:
            kept = well[r]
            r, p = r[kept], p[kept]
        # R^-1 += u u^T / (1 - s_p) with u = R^-1 h_p = Y[p]
        coef = 1.0 / np.maximum(1.0 - s[r, p], 1e-300)
        u = y[r, p]
        y[r] += (np.einsum("bnm,bm->bn", y[r], h[r, p]) * coef[:, None])[..., None] * u[:, None, :]
        growth[r] *= np.maximum(coef, 1.0)
    # Scheduled sensors behind a sure failure are decoded after it and fail: keep them in the
    # chain (step eps 1) so the order is complete.
    order = np.where(scheduled & (order == access.UNSCHEDULED), n_sensors, order)
    return access.Decoding(
        step_eps=step_eps.reshape(*batch, n_sensors),
        chain=np.zeros((*batch, n_sensors), dtype=np.int64),
        order=order.reshape(*batch, n_sensors),
    )


def sic_decoding_v1(gains, channel, power, noise, blocklength=200, rate=2.0):
    """core.access.sic_decoding as (..., N, N) numpy masks, before it was compiled
    (core.kernels.sic): the same bits. Arguments and returns as core.access.sic_decoding."""
    gains, channel, power = access._check_shapes(gains, channel, power)
    received = access._scheduled_gain(gains, channel) * power  # (..., N) watts
    scheduled = received > 0
    n = received.shape[-1]
    idx = np.arange(n)
    same = (channel[..., :, None] == channel[..., None, :]) & scheduled[..., None, :]
    # before[n, i]: signal i is decoded before signal n on the same channel.
    stronger = received[..., None, :] > received[..., :, None]
    tie_first = (received[..., None, :] == received[..., :, None]) & (idx[None, :] < idx[:, None])
    before = same & (stronger | tie_first)
    later = same & ~before & (idx[None, :] != idx[:, None])
    interference = np.where(later, received[..., None, :], 0.0).sum(-1)
    sinr = received / (interference + noise)
    return access.Decoding(
        step_eps=np.where(scheduled, block_error_rate(sinr, blocklength, rate), 1.0),
        chain=channel,
        order=np.where(scheduled, before.sum(-1), access.UNSCHEDULED),
    )


def predecessors_v1(decoding):
    """(..., N, N) bool: ``[n, j]`` is True iff step j must succeed for n to be delivered."""
    scheduled = decoding.order != access.UNSCHEDULED
    same = decoding.chain[..., :, None] == decoding.chain[..., None, :]
    earlier = decoding.order[..., None, :] <= decoding.order[..., :, None]
    return same & earlier & scheduled[..., None, :] & scheduled[..., :, None]


def failure_v1(decoding):
    """core.access.Decoding.failure as (..., N, N) numpy masks (before core.kernels)."""
    scheduled = decoding.order != access.UNSCHEDULED
    if decoding.solo:
        return np.where(scheduled, decoding.step_eps, 1.0)
    with np.errstate(divide="ignore"):
        log_ok = np.log1p(-decoding.step_eps)
    log_ok = np.where(scheduled, log_ok, 0.0)
    total = np.where(predecessors_v1(decoding), log_ok[..., None, :], 0.0).sum(-1)
    return np.where(scheduled, 0.0 - np.expm1(total), 1.0)


def sample_delivery_v1(decoding, uniforms):
    """core.access.sample_delivery as (..., N, N) numpy masks (before core.kernels)."""
    step_ok = (uniforms >= decoding.step_eps) & (decoding.order != access.UNSCHEDULED)
    if decoding.solo:
        return step_ok
    blocked = predecessors_v1(decoding) & ~step_ok[..., None, :]
    return step_ok & ~blocked.any(-1)


def markov_step_v1(channels, levels, uniforms):
    """core.channel.MarkovChannels.step as numpy gathers (before core.kernels.markov_step),
    on its own table: one float per entry, alias + keep probability."""
    from core.channel import alias_tables

    n, m, h, _ = channels.transitions.shape
    keep, alias = alias_tables(channels.transitions.reshape(n * m * h, h))
    alias = np.where(keep >= 1.0, np.arange(h), alias)
    table = (alias + np.where(keep >= 1.0, 0.0, keep)).ravel()
    base = (np.arange(n * m) * h * h).reshape(n, m)
    scaled = uniforms * h
    column = np.minimum(scaled.astype(np.int64), h - 1)
    entry = table[base + levels * h + column]
    alias = entry.astype(np.int64)  # floor: entries are >= 0
    return np.where(scaled - column < entry - alias, column, alias)


def plan_v2(scenario, weight, csi, cap, radio, allowed=None, levels=4, with_failure=False):
    """core.packing.plan as the composition of core.packing.pack, assign and plan_failure
    (before core.kernels.plan_start / plan_finish did it in two calls): the exact oracle of
    the faster one. Arguments and returns as core.packing.plan."""
    from core.packing import TIE, assign, pack, plan_failure

    weight, csi = np.asarray(weight, dtype=np.float64), np.asarray(csi, dtype=np.float64)
    cap = np.broadcast_to(np.asarray(cap, dtype=np.float64), weight.shape)
    tried = cap[..., None] / 2.0 ** np.arange(levels)
    channel, power = pack(weight, csi, tried, radio, allowed)
    oma = assign(weight, csi, cap, radio, allowed)
    oma_power = np.where(oma >= 0, cap, 0.0)
    # Both plans decoded in one batched call (rows are independent: the same numbers as two).
    both = plan_failure(scenario, np.concatenate([csi, csi]), np.concatenate([channel, oma]),
                        np.concatenate([power, oma_power]), radio)
    packed_failure, oma_failure = both[: len(csi)], both[len(csi):]
    packed_value = ((1.0 - packed_failure) * weight).sum(-1)
    use_oma = (((1.0 - oma_failure) * weight).sum(-1)
               > packed_value + TIE * np.abs(packed_value))[:, None]  # near-ties: the packing
    chosen = np.where(use_oma, oma, channel), np.where(use_oma, oma_power, power)
    if with_failure:
        return (*chosen, np.where(use_oma, oma_failure, packed_failure))
    return chosen


def plan_rows_v2(scenario, weight, csi, cap, allowed, radio, levels=4):
    """core.packing.plan_rows as :func:`plan_v2` (the numpy composition)."""
    from core.packing import power_matrix

    channel, power, failure = plan_v2(scenario, weight, csi, cap, radio, allowed, levels,
                                      with_failure=True)
    matrix = (power_matrix(channel, power, csi.shape[-1]) if scenario == 3
              else np.zeros((*channel.shape, 0)))
    return channel, power, failure, matrix


def step_virtual_v1(sim, actions):
    """core.env.Simulator.step_virtual as it was: the mapping, then Simulator.step."""
    return sim.step(sim.to_allocation(actions))


def markov_advance_v1(channels, levels, uniforms, gains, out=None):
    """core.channel.MarkovChannels.advance as numpy gathers and a gain lookup."""
    out = levels if out is None else out
    out[...] = markov_step_v1(channels, levels, np.reshape(uniforms, levels.shape))
    gains[...] = channels.gains(out)


def expected_next_v1(costs, aoi, failure):
    """core.plant.CostTable.expected_next as numpy expressions (before core.kernels.
    expected_cost)."""
    failure = np.asarray(failure, dtype=np.float64)
    j_fail = costs(np.asarray(aoi) + 1)
    with np.errstate(over="ignore", invalid="ignore"):
        return ((1.0 - failure) * costs.table[:, 1]
                + np.where(failure > 0, failure * j_fail, 0.0)).sum(-1)


def map_oma_v1(action, n_channels):
    """core.mapping.map_oma's channels by numpy: the stable argsort of -action, ranks put back."""
    action = np.asarray(action, dtype=np.float64)
    ranked = np.argsort(-action, axis=-1, kind="stable")
    k = min(n_channels, action.shape[-1])
    channel = np.full(action.shape, -1, dtype=np.int64)
    np.put_along_axis(channel, ranked[..., :k], np.arange(k), axis=-1)
    return channel


def oma_eps_v1(gains, channel, p_max, noise, blocklength=200, rate=2.0):
    """core.access.oma_decoding's step errors by numpy: the own channel's SNR, then the BLER."""
    picked = np.take_along_axis(gains, np.maximum(channel, 0)[..., None], -1)[..., 0]
    snr = np.where(channel >= 0, picked, 0.0) * (p_max / noise)
    return np.where(channel >= 0, block_error_rate(snr, blocklength, rate), 1.0)
