"""Compiled loops (numba) behind core.packing and core.access: one row at a time, no tensors.

The numpy versions these replace (kept in tests/oracles.py) built every candidate as a slice of
a (B, M, L, k, k) tensor, or ran one Python-level round of numpy calls per decoding step; here
each row is a plain loop over its own sensors, with memory linear in the batch.

Where a kernel must return the bits of its numpy version (the packing: its ``rise > 0`` and
near-tie tests see rounding), it does the same arithmetic in the same order: the same libm
``log1p``/``expm1``, scipy's own ``ndtr`` (called through its C entry point), and numpy's
summation order (:func:`_np_sum`). Compiled code is cached next to this file
(``cache=True``), so only the first process after a change compiles; it runs without the GIL
(``nogil=True``), so a decision in the service's worker threads leaves the event loop free.
"""

from __future__ import annotations

import functools
import math

import llvmlite.binding as llvm
import numpy as np
from llvmlite import ir
from numba import njit
from numba.core import cgutils, types
from numba.extending import get_cython_function_address, intrinsic

from core.bler import LOG2E, block_error_rate

# scipy.special.ndtr's C function, by a symbol name the cached code links against in every
# process (a ctypes pointer would be baked into the code and make it uncacheable).
_NDTR = "core_kernels_scipy_ndtr"
llvm.add_symbol(_NDTR, get_cython_function_address("scipy.special.cython_special",
                                                   "__pyx_fuse_1ndtr"))

LOG2E_SQ = LOG2E**2  # as core.bler computes it, so the same bits


@intrinsic
def _ndtr(typingctx, x):
    """scipy.special.ndtr of a float64 (its ``double (double, int skip_dispatch)`` entry)."""
    def codegen(context, builder, signature, args):
        fnty = ir.FunctionType(ir.DoubleType(), [ir.DoubleType(), ir.IntType(32)])
        fn = cgutils.get_or_insert_function(builder.module, fnty, _NDTR)
        return builder.call(fn, [args[0], ir.Constant(ir.IntType(32), 0)])

    return types.float64(types.float64), codegen


@njit(cache=True, nogil=True)
def _np_sum(a, n, length):
    """``numpy.add.reduce`` of a contiguous run of ``length`` values, ``a[:n]`` then zeros, bit
    for bit: numpy's pairwise summation (sequential below 8 terms, 8 accumulators up to 128,
    halves above), whose rounding depends on ``length``. The zeros are not visited: adding
    one changes no sum but the sign of a zero one, which no caller reads."""
    if length < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return res
    if length <= 128:
        r0 = a[0] if n > 0 else 0.0
        r1 = a[1] if n > 1 else 0.0
        r2 = a[2] if n > 2 else 0.0
        r3 = a[3] if n > 3 else 0.0
        r4 = a[4] if n > 4 else 0.0
        r5 = a[5] if n > 5 else 0.0
        r6 = a[6] if n > 6 else 0.0
        r7 = a[7] if n > 7 else 0.0
        blocks = length - length % 8
        end = min(n, blocks)
        i = 8
        while i + 8 <= end:
            r0 += a[i]
            r1 += a[i + 1]
            r2 += a[i + 2]
            r3 += a[i + 3]
            r4 += a[i + 4]
            r5 += a[i + 5]
            r6 += a[i + 6]
            r7 += a[i + 7]
            i += 8
        if i < end:  # a block cut short by the zeros
            r0 += a[i]
            r1 += a[i + 1] if i + 1 < end else 0.0
            r2 += a[i + 2] if i + 2 < end else 0.0
            r3 += a[i + 3] if i + 3 < end else 0.0
            r4 += a[i + 4] if i + 4 < end else 0.0
            r5 += a[i + 5] if i + 5 < end else 0.0
            r6 += a[i + 6] if i + 6 < end else 0.0
        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        for i in range(blocks, n):
            res += a[i]
        return res
    half = length // 2
    half -= half % 8
    return _np_sum(a, min(n, half), half) + _np_sum(a[half:], max(n - half, 0), length - half)


#: Relative distance by which an SINR edge of core.bler.block_error_rate found by bisection is
#: moved before it is trusted: far beyond any rounding wiggle of the function near the edge.
MARGIN = 1e-6


def _edge(blocklength: float, rate: float, holds) -> float:
    """The SINR at which ``holds(eps)`` starts to hold as the SINR grows (eps =
    core.bler.block_error_rate, decreasing), by bisection; 0 if it holds for every SINR > 0."""
    def at(s):
        return holds(float(block_error_rate(s, blocklength, rate)))

    hi = 2.0**rate - 1.0  # eps = 1/2
    while not at(hi):
        hi *= 2.0
    lo = hi
    while lo > 0.0 and at(lo):
        lo *= 0.5
    for _ in range(2000):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        lo, hi = (lo, mid) if at(mid) else (mid, hi)
    return hi


@functools.cache
def saturation(blocklength: float, rate: float) -> tuple[float, float]:
    """SINRs ``(low, high)``: core.bler.block_error_rate is exactly 1 at or below ``low`` and
    exactly 0 at or above ``high``, so :func:`bler` skips its libm calls there (most SINRs of
    the paper's channels)."""
    return ((1.0 - MARGIN) * _edge(blocklength, rate, lambda e: e < 1.0),
            (1.0 + MARGIN) * _edge(blocklength, rate, lambda e: e == 0.0))


@functools.cache
def below_band(blocklength: float, rate: float, level: float) -> tuple[float, float]:
    """SINRs ``(lo, hi)``: the error rate is ``>= level`` at or below ``lo`` and ``< level``
    at or above ``hi``; in between, compute it."""
    edge = _edge(blocklength, rate, lambda e: e < level)
    return (1.0 - MARGIN) * edge, (1.0 + MARGIN) * edge


@njit(cache=True, nogil=True)
def bler(snr, blocklength, rate, low, high):
    """core.bler.block_error_rate of one SINR, with its arithmetic in its order; ``low``,
    ``high`` from :func:`saturation`."""
    if snr >= high:
        return 0.0
    if snr <= low or not snr > 0:
        return 1.0
    log1p = math.log1p(snr)
    capacity = log1p * LOG2E
    dispersion = -math.expm1(-2.0 * log1p) * LOG2E_SQ
    x = (capacity - rate) * math.sqrt(blocklength) / math.sqrt(dispersion)
    return _ndtr(-x)


@njit(cache=True, nogil=True)
def _group_value(rx, w, real, k, noise, radio, memo_sinr, memo_log, log_ok, terms, scratch):
    """``sum_i (1 - f_i) w_i`` of one channel's SIC group: ``rx``, ``w`` (real,) received
    powers (watts) and weights in sensor order, as a group padded to k slots with empty ones.
    The arithmetic of the numpy packing (tests/oracles.py ``pack_v2``): masked length-k sums
    in slot order. ``radio`` is ``(blocklength, rate, low, high)`` (:func:`bler`'s
    arguments).

    ``memo_sinr``, ``memo_log`` (real,) hold an SINR and its step's ``log(1 - eps)`` per slot,
    seen before (NaN: none): a step whose SINR has those bits takes that value without
    computing it (it is a function of the SINR alone), and every step computed leaves its own
    there. A member that the group's newcomer does not interfere with keeps its SINR, so it is
    decoded once per group rather than once per candidate."""
    sure = True  # every step succeeds surely: then every chain's log sum is a zero
    for i in range(real):
        if rx[i] > 0:
            for j in range(real):  # j decoded after i (weaker; ties: higher index) interferes
                later = rx[j] < rx[i] or (rx[j] == rx[i] and j > i)
                scratch[j] = rx[j] if later else 0.0
            sinr = rx[i] / (_np_sum(scratch, real, k) + noise)
            if sinr != memo_sinr[i]:
                memo_sinr[i], memo_log[i] = sinr, _log_ok(bler(sinr, *radio))
            log_ok[i] = memo_log[i]
            sure &= log_ok[i] == 0.0
        else:
            log_ok[i] = 0.0
    for i in range(real):
        if rx[i] > 0 and sure:
            terms[i] = w[i]
        elif rx[i] > 0:
            for j in range(real):  # j decoded no later than i
                first = rx[j] > rx[i] or (rx[j] == rx[i] and j <= i)
                scratch[j] = log_ok[j] if first else 0.0
            total = _np_sum(scratch, real, k)
            # expm1 keeps the sign of a zero, and 0.0 - (+-0.0) is 0.0: a sure chain gives w.
            terms[i] = w[i] if total == 0.0 else (1.0 - (0.0 - math.expm1(total))) * w[i]
        else:
            terms[i] = (1.0 - 1.0) * w[i]
    return _np_sum(terms, real, k)


@njit(cache=True, nogil=True)
def pack(weight, csi, levels, allowed, order, noise, radio, tie):
    """core.packing.pack on arrays: ``weight`` (B, N), ``csi`` (B, N, M), ``levels`` (B, N, L)
    watts, ``allowed`` (B, N, M) bool, ``order`` (B, N) the visiting order (decreasing weight,
    stable), ``radio`` as :func:`_group_value` has it. Returns channel (B, N) int64 (-1 =
    none) and power (B, N) watts.

    Candidate groups are padded to the batch's largest group + 1, as the numpy version's
    (B, M, L, k) tensors were, because numpy's summation order depends on that length.

    The scan of a sensor's candidates (in index order, channel-major) stops early where the
    result is already decided: no candidate's rise exceeds the sensor's weight ``ws`` (its own
    term is at most ``ws``, and a sensor added to a SIC group lowers every other member's
    success: more interference above it, one more step in the chain below it) by more than the
    rounding slack (of the heaviest group among the channels not scanned yet), so the final
    threshold ``top - tie ws`` is at most the larger of the best rise so far and ``ws +
    slack``, less ``tie ws``. A rise at or above that, with no earlier rise within ``tie ws``
    of the best so far, is the one the full scan would pick. Rows with a negative or
    non-finite weight, or a non-finite gain (where a NaN can win), always scan in full.

    On the same rows, a candidate whose rise is bounded (by ``ws`` times its own step's success,
    ``1 - eps`` at :func:`_own_sinr`: its chain's success is at most that, and the other
    members lose by its arrival; with the same slack) below ``top - tie ws`` of the candidates
    scanned so far is not evaluated: the final threshold is no lower, so the full scan would
    neither pick it nor take its rise as the top.
    Every row keeps, per group slot, an SINR and its step error (:func:`_group_value`'s memo):
    a candidate decodes only the steps whose SINR it changes, mostly the newcomer's and those
    of the members it interferes with.
    """
    b, n, m = csi.shape
    n_levels = levels.shape[-1]
    members = np.full((b, m, n + 1), n, dtype=np.int64)  # ids per group, ascending; n = empty
    received = np.zeros((b, m, n + 1))
    count = np.zeros((b, m), dtype=np.int64)
    value = np.zeros((b, m))
    channel = np.full((b, n), -1, dtype=np.int64)
    power = np.zeros((b, n))
    rise = np.empty(m * n_levels)
    rx = np.empty(n + 1)
    w = np.empty(n + 1)
    ids = np.empty(n + 1, dtype=np.int64)
    log_ok = np.empty(n + 1)
    terms = np.empty(n + 1)
    scratch = np.empty(n + 1)
    memo_sinr = np.full((b, m, n + 1), np.nan)  # an SINR and its log(1 - eps) per group slot
    memo_log = np.zeros((b, m, n + 1))
    cand_sinr = np.full(n + 1, np.nan)  # the same, in the slots of the candidate in hand
    cand_log = np.zeros(n + 1)
    filled = -1  # the channel whose candidate slots cand_* hold
    group_weight = np.zeros((b, m))  # the members' weights, the scale of the rounding
    heavier = np.empty(m)
    early = _can_stop_early(weight, csi, levels)
    largest = 0
    for rank in range(n):
        k = largest + 1
        for r in range(b):
            s = order[r, rank]
            ws = weight[r, s]
            heaviest = 0.0  # the heaviest group from channel c on: the scale of the slack
            for c in range(m - 1, -1, -1):
                heaviest = max(heaviest, group_weight[r, c])
                heavier[c] = heaviest
            best, top = -1, -np.inf
            for c in range(m):
                decided = ws + 1e-12 * (heavier[c] + ws) - tie * ws  # 100x any rise's rounding
                if not allowed[r, s, c]:
                    for lvl in range(n_levels):
                        rise[c * n_levels + lvl] = -np.inf
                    continue
                _candidate(members[r, c], received[r, c], s, k, n, weight[r], ids, rx, w)
                at = _slot_of(members[r, c], s, k)
                real = count[r, c] + 1
                for i in range(real):  # the group's memo, in candidate slots
                    if i != at:
                        cand_sinr[i] = memo_sinr[r, c, i if i < at else i - 1]
                        cand_log[i] = memo_log[r, c, i if i < at else i - 1]
                filled = c
                for lvl in range(n_levels):
                    i = c * n_levels + lvl
                    rx[at] = csi[r, s, c] * levels[r, s, lvl]
                    if early[r]:
                        cand_sinr[at] = _own_sinr(rx, at, real, noise)
                        eps = bler(cand_sinr[at], *radio)
                        cand_log[at] = _log_ok(eps)
                        if (1.0 - eps) * ws + 1e-12 * (heavier[c] + ws) < top - tie * ws:
                            rise[i] = -np.inf  # below the final threshold: never picked
                            continue
                    else:
                        cand_sinr[at] = np.nan
                    rise[i] = (_group_value(rx, w, real, k, noise, radio, cand_sinr, cand_log,
                                            log_ok, terms, scratch) - value[r, c])
                    top = max(top, rise[i])
                    threshold = top - tie * ws
                    if early[r] and rise[i] >= max(decided, threshold) and _first_within(
                            rise, i, threshold):
                        best = i
                        break
                if best >= 0:
                    break
            if best < 0:
                top = rise[0]
                for i in range(1, rise.size):  # numpy's max: a NaN wins
                    if rise[i] > top or math.isnan(rise[i]):
                        top = rise[i]
                threshold = top - tie * ws
                best = 0
                for i in range(rise.size):
                    if rise[i] >= threshold:
                        best = i
                        break
            if not rise[best] > 0:
                continue
            c, lvl = best // n_levels, best % n_levels
            _candidate(members[r, c], received[r, c], s, k, n, weight[r], ids, rx, w)
            at = _slot_of(members[r, c], s, k)
            rx[at] = csi[r, s, c] * levels[r, s, lvl]
            real = count[r, c] + 1
            if filled == c:  # cand_* are in this group's candidate slots (any pair is valid)
                memo_sinr[r, c, :real] = cand_sinr[:real]
                memo_log[r, c, :real] = cand_log[:real]
            else:  # the members keep theirs, one slot up from the newcomer's
                for i in range(real - 1, at, -1):
                    memo_sinr[r, c, i] = memo_sinr[r, c, i - 1]
                    memo_log[r, c, i] = memo_log[r, c, i - 1]
                memo_sinr[r, c, at] = np.nan
            members[r, c, :k] = ids[:k]
            received[r, c, :k] = rx[:k]
            count[r, c] += 1
            value[r, c] += rise[best]
            group_weight[r, c] += ws
            channel[r, s] = c
            power[r, s] = levels[r, s, lvl]
        largest = count.max()
    return channel, power


@njit(cache=True, nogil=True)
def _log_ok(eps):
    """``log(1 - eps)`` of a step, -0.0 for a sure one (as log1p(-0.0) is)."""
    return -0.0 if eps == 0.0 else math.log1p(-eps)


@njit(cache=True, nogil=True)
def _own_sinr(rx, at, real, noise):
    """The SINR of the own SIC step of the sensor in slot ``at`` of a group (``rx`` (real,)
    watts), interfered by the members decoded after it (their sum in slot order)."""
    interference = 0.0
    for j in range(real):
        if rx[j] < rx[at] or (rx[j] == rx[at] and j > at):
            interference += rx[j]
    return rx[at] / (interference + noise)


@njit(cache=True, nogil=True)
def _can_stop_early(weight, csi, levels):
    """(B,) bool: :func:`pack`'s early stop holds on the row: its weights are >= 0 and they,
    their sum, the gains and the levels are finite."""
    b = csi.shape[0]
    out = np.empty(b, dtype=np.bool_)
    for r in range(b):
        out[r] = (weight[r].min() >= 0 and math.isfinite(weight[r].sum())
                  and np.isfinite(csi[r]).all() and np.isfinite(levels[r]).all())
    return out


@njit(cache=True, nogil=True)
def _first_within(rise, i, threshold):
    """Whether ``rise[i]`` is the first of ``rise[:i + 1]`` at or above ``threshold``."""
    for j in range(i):
        if rise[j] >= threshold:
            return False
    return rise[i] >= threshold


@njit(cache=True, nogil=True)
def _slot_of(members, s, k):
    """Where sensor ``s`` goes in a group's first k - 1 slots (ids ascending)."""
    at = 0
    for i in range(k - 1):
        if members[i] < s:
            at += 1
    return at


@njit(cache=True, nogil=True)
def _candidate(members, received, s, k, n, weight, ids, rx, w):
    """Fill ``ids``, ``rx``, ``w`` (k,) with the group plus sensor ``s`` in its id slot (its
    received power left for the caller), empty slots weighing 0."""
    at = _slot_of(members, s, k)
    for i in range(k):
        src = i if i < at else i - 1
        if i == at:
            ids[i] = s
            rx[i] = 0.0
        else:
            ids[i] = members[src]
            rx[i] = received[src]
        w[i] = weight[ids[i]] if ids[i] < n else 0.0


def bler_args(blocklength, rate) -> tuple[float, float, float, float]:
    """``(blocklength, rate, low, high)``: :func:`bler`'s arguments after the SINR."""
    blocklength, rate = float(blocklength), float(rate)
    return (blocklength, rate, *saturation(blocklength, rate))


@njit(cache=True, nogil=True)
def irc_sic(h, radio, sure, refresh_above, inverse_below, tie, unscheduled):
    """core.access.irc_sic_decoding's rounds, row by row: ``h`` (B, N, M) signatures in noise
    units, ``radio`` as :func:`_group_value` has it, ``sure`` = (:func:`below_band` of the
    sure level, the level), the other arguments core.access's constants. Returns ``step_eps`` (B, N) and
    ``order`` (B, N) int64. Only the remaining sensors' rows of ``Y`` are kept up to date, and
    an error rate is computed only where it is needed (a decoded step, an SINR in the band
    where sure or not is not known from the SINR alone)."""
    b, n, m = h.shape
    sure_lo, sure_hi, sure_level = sure
    step_eps = np.ones((b, n))
    order = np.full((b, n), unscheduled, dtype=np.int64)
    y = np.zeros((n, m))
    chol = np.empty((m, m))
    xt = np.empty((m, n))
    col = np.zeros(n, dtype=np.int64)
    q, y_pending = 0, False
    s = np.zeros(n)
    sinr = np.empty(n)
    is_sure = np.empty(n, dtype=np.bool_)
    u = np.empty(m)
    terms = np.empty(m)
    remaining = np.empty(n, dtype=np.bool_)
    scheduled = np.empty(n, dtype=np.bool_)
    for r in range(b):
        hr = h[r]
        for i in range(n):
            scheduled[i] = False
            for j in range(m):
                scheduled[i] |= hr[i, j] > 0
        remaining[:] = scheduled
        well = m + (hr * hr).sum() < inverse_below  # trace of R = I + H^T H
        decoded, alive, growth = 0, True, np.inf
        while alive and remaining.any():
            if well:
                fresh = growth > refresh_above
                if fresh:  # Z = L^-1 H^T only: s_n = |z_n|^2; Y when a downdate needs it
                    q = _factor_and_forward(hr, remaining, chol, xt, col)
                    growth = 1.0
                    y_pending = True
                for i in range(n):
                    if remaining[i]:
                        for j in range(m):
                            terms[j] = xt[j, col[i]] * xt[j, col[i]] if fresh else (
                                y[i, j] * hr[i, j])
                        s[i] = _np_sum(terms, m, m)
                        sinr[i] = s[i] / max(1.0 - s[i], 1e-300)
                    else:
                        sinr[i] = -np.inf
            else:
                _irc_sinr(hr, remaining, sinr)
            n_sure = 0
            for i in range(n):
                is_sure[i] = remaining[i] and (sinr[i] >= sure_hi or (
                    sinr[i] > sure_lo and bler(max(sinr[i], 0.0), *radio) < sure_level))
                n_sure += is_sure[i]
            if n_sure:
                # Block round: every sure signal at once, by decreasing SINR (ties: lower index).
                ranked = np.argsort(np.where(is_sure, -sinr, np.inf), kind="mergesort")
                for place in range(n_sure):
                    i = ranked[place]
                    order[r, i] = decoded + place
                    step_eps[r, i] = bler(max(sinr[i], 0.0), *radio)
                    remaining[i] = False
                decoded += n_sure
                growth = np.inf
                continue
            # Uncertain round: the first of the near-maxima, then a rank-one downdate of Y.
            top = sinr.max() * (1.0 - tie)
            p = 0
            for i in range(n):
                if sinr[i] >= top:
                    p = i
                    break
            step_eps[r, p] = bler(max(sinr[p], 0.0), *radio)
            order[r, p] = decoded
            decoded += 1
            remaining[p] = False
            alive = step_eps[r, p] < 1.0  # after a sure failure nothing more is delivered
            if well:
                if y_pending:  # Y = Z^T L^-1 of the rows Z was built for (p among them)
                    _backward_to_y(chol, xt, q, col, y)
                    y_pending = False
                # R^-1 += u u^T / (1 - s_p) with u = R^-1 h_p = Y[p]
                coef = 1.0 / max(1.0 - s[p], 1e-300)
                u[:] = y[p]
                for i in range(n):
                    if remaining[i]:
                        t = 0.0
                        for j in range(m):
                            t += y[i, j] * hr[p, j]
                        t *= coef
                        for j in range(m):
                            y[i, j] += t * u[j]
                growth *= max(coef, 1.0)
        # Scheduled sensors behind a sure failure are decoded after it and fail: kept in the
        # chain (step eps 1) so the order is complete.
        for i in range(n):
            if scheduled[i] and order[r, i] == unscheduled:
                order[r, i] = n
    return step_eps, order


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def _factor_and_forward(h, remaining, chol, xt, col):
    """``R = I + sum_{remaining i} h_i h_i^T`` (noise units) as ``L L^T`` (into ``chol``
    (M, M)) and ``Z = L^-1 H^T`` of the remaining signatures (into the first q columns of
    ``xt`` (M, N); ``col[i]`` the column of sensor i, -1 if not remaining), so that
    ``s_i = h_i^T R^-1 h_i = |z_i|^2``. Returns q.

    Every loop runs along contiguous rows of ``xt`` (R's entries as dot products of its rows),
    with no LAPACK call and no allocation: this is most of an S3 slot's time. The dot
    products may be reassociated (vectorised; ``fastmath`` reassoc/contract only: infinities
    and NaNs keep their meaning), so the result is within rounding of ``h @ inv(R)``
    (tests/oracles.py), not its bits, as LAPACK's was."""
    n, m = h.shape
    q = 0
    for i in range(n):
        col[i] = -1
        if remaining[i]:
            for a in range(m):
                xt[a, q] = h[i, a]
            col[i] = q
            q += 1
    for a in range(m):  # lower triangle of R
        xa = xt[a]
        for c in range(a + 1):
            xc = xt[c]
            t = 0.0
            for k in range(q):
                t += xa[k] * xc[k]
            chol[a, c] = t
        chol[a, a] += 1.0
    for j in range(m):  # R = L L^T in place (R is positive definite: I + a Gram matrix)
        d = chol[j, j]
        for c in range(j):
            d -= chol[j, c] * chol[j, c]
        d = math.sqrt(d)
        chol[j, j] = d
        for i in range(j + 1, m):
            t = chol[i, j]
            for c in range(j):
                t -= chol[i, c] * chol[j, c]
            chol[i, j] = t / d
    for a in range(m):  # L Z = H^T, all signatures at once
        xa = xt[a]
        for c in range(a):
            f = chol[a, c]
            xc = xt[c]
            for k in range(q):
                xa[k] -= f * xc[k]
        inv = 1.0 / chol[a, a]
        for k in range(q):
            xa[k] *= inv
    return q


@njit(cache=True, nogil=True)
def _backward_to_y(chol, xt, q, col, y):
    """``Y = H R^-1`` from :func:`_factor_and_forward`'s factor and ``Z`` (solving
    ``L^T X = Z`` in place), into the rows of ``y`` (N, M) of the q sensors Z holds."""
    m = chol.shape[0]
    for a in range(m - 1, -1, -1):
        for c in range(a + 1, m):
            f = chol[c, a]
            for k in range(q):
                xt[a, k] -= f * xt[c, k]
        inv = 1.0 / chol[a, a]
        for k in range(q):
            xt[a, k] *= inv
    for i in range(col.size):
        if col[i] >= 0:
            for a in range(m):
                y[i, a] = xt[a, col[i]]


@njit(cache=True, nogil=True)
def _irc_sinr(h, remaining, sinr):
    """core.access's SVD form of the IRC SINRs (for R too ill-conditioned to invert) of one
    row, into ``sinr`` (N,): ``s_n = sum_k U_nk^2 S_k^2 / (1 + S_k^2)``, ``1 - s_n =
    sum_k U_nk^2 / (1 + S_k^2)`` (S padded with zeros), -inf where not remaining."""
    n, m = h.shape
    u, sv, _ = np.linalg.svd(h * remaining.reshape(-1, 1))
    # Singular values under the SVD's own error are zero (numpy.linalg.matrix_rank's rule).
    rtol = max(n, m) * np.finfo(np.float64).eps
    s2 = np.zeros(n)
    for k in range(sv.size):
        s2[k] = sv[k] * sv[k] if sv[k] > rtol * sv[0] else 0.0
    for i in range(n):
        s, one_minus_s = 0.0, 0.0
        for k in range(n):
            w = u[i, k] * u[i, k]
            s += w * (s2[k] / (1.0 + s2[k]))
            one_minus_s += w / (1.0 + s2[k])
        sinr[i] = s / max(one_minus_s, 1e-300) if remaining[i] else -np.inf


@njit(cache=True, nogil=True)
def sic(received, channel, noise, radio):
    """core.access.sic_decoding's steps: ``received`` (B, N) watts (0 = not scheduled),
    ``channel`` (B, N). Returns ``step_eps`` (B, N) and the position of each scheduled sensor
    in its channel's chain (B, N) int64 (-1 where not scheduled), with its arithmetic (the
    interference as numpy's length-N masked sum)."""
    b, n = received.shape
    step_eps = np.ones((b, n))
    position = np.full((b, n), -1, dtype=np.int64)
    scratch = np.empty(n)
    for r in range(b):
        rx, ch = received[r], channel[r]
        for i in range(n):
            if not rx[i] > 0:
                continue
            before = 0
            for j in range(n):
                same = ch[j] == ch[i] and rx[j] > 0 and j != i
                first = rx[j] > rx[i] or (rx[j] == rx[i] and j < i)
                before += same and first
                scratch[j] = rx[j] if same and not first else 0.0  # decoded later: interferes
            position[r, i] = before
            step_eps[r, i] = bler(rx[i] / (_np_sum(scratch, n, n) + noise), *radio)
    return step_eps, position


@njit(cache=True, nogil=True)
def chain_failure(step_eps, chain, order, unscheduled):
    """core.access.Decoding.failure: (B, N) probability that a packet is not delivered, with
    its arithmetic (log-domain products as numpy's length-N masked sums)."""
    b, n = step_eps.shape
    failure = np.ones((b, n))
    log_ok = np.empty(n)
    scratch = np.empty(n)
    for r in range(b):
        for j in range(n):
            log_ok[j] = math.log1p(-step_eps[r, j]) if order[r, j] != unscheduled else 0.0
        for i in range(n):
            if order[r, i] == unscheduled:
                continue
            for j in range(n):
                before = (chain[r, j] == chain[r, i] and order[r, j] <= order[r, i]
                          and order[r, j] != unscheduled)
                scratch[j] = log_ok[j] if before else 0.0
            failure[r, i] = 0.0 - math.expm1(_np_sum(scratch, n, n))
    return failure


@njit(cache=True, nogil=True)
def chain_delivery(step_eps, chain, order, uniforms, unscheduled):
    """core.access.sample_delivery: (B, N) bool, delivered iff its own step and every earlier
    step of its chain succeed (step j succeeds iff ``uniforms[j] >= step_eps[j]``)."""
    b, n = step_eps.shape
    delivered = np.zeros((b, n), dtype=np.bool_)
    ok = np.empty(n, dtype=np.bool_)
    for r in range(b):
        for j in range(n):
            ok[j] = uniforms[r, j] >= step_eps[r, j] and order[r, j] != unscheduled
        for i in range(n):
            if not ok[i]:
                continue
            delivered[r, i] = True
            for j in range(n):
                if (not ok[j] and chain[r, j] == chain[r, i] and order[r, j] <= order[r, i]
                        and order[r, j] != unscheduled):
                    delivered[r, i] = False
                    break
    return delivered


@njit(cache=True, nogil=True)
def markov_step(levels, uniforms, fraction, outcomes, base, n_levels, gain_levels, out, gains):
    """core.channel.MarkovChannels.step: ``levels`` (B, K) int64 and ``uniforms`` (B, K) in
    [0, 1) (any strides) of K chains per row, chain k's alias rows from entry ``base[k]`` on of
    ``fraction`` and ``outcomes`` (flat, 2 per entry; core.channel.step_tables); writes the
    next levels into ``out`` (B, K) int64 (may be ``levels`` itself) and their power gains
    ``gain_levels[level]`` into ``gains`` (B, K) float64.

    One pass, the gains looked up on the way (the next step's observation, mapping and
    decoder all read them); row views and unsigned table indices (no wraparound test per
    lookup); the outcome picked by an index computed from the comparison, without a branch."""
    for r in range(levels.shape[0]):
        level_row, u_row, out_row, gain_row = levels[r], uniforms[r], out[r], gains[r]
        for k in range(levels.shape[1]):
            scaled = u_row[k] * n_levels
            column = min(int(scaled), n_levels - 1)
            entry = np.uint64(base[k] + level_row[k] * n_levels + column)
            kept = np.uint64(scaled - column < fraction[entry])
            level = outcomes[np.uint64(2) * entry + kept]
            out_row[k] = level
            gain_row[k] = gain_levels[np.uint64(level)]


@njit(cache=True, nogil=True)
def _clamp(x):
    """numpy.clip(x, -1, 1) of a float (a NaN stays NaN, -0.0 stays -0.0)."""
    if x < -1.0:
        return -1.0
    if x > 1.0:
        return 1.0
    return x


@njit(cache=True, nogil=True)
def map_sic_proposed(action, n, bits, m, p_max):
    """core.mapping.map_sic_proposed on rows: ``action`` (B, N (bits + 1)) (float32 or
    float64). Returns channel (B, N) int64 (-1 = none) and power (B, N) watts, its bits."""
    b = action.shape[0]
    channel = np.full((b, n), -1, dtype=np.int64)
    power = np.zeros((b, n))
    for r in range(b):
        for i in range(n):
            at = i * (bits + 1)
            code = 0
            for k in range(bits):
                code = 2 * code + (1 if np.float64(action[r, at + k]) > 0 else 0)
            if 1 <= code <= m:
                channel[r, i] = code - 1
                power[r, i] = p_max * ((_clamp(np.float64(action[r, at + bits])) + 1.0) / 2.0)
    return channel, power


@njit(cache=True, nogil=True)
def irc_signatures(action, gains, n, m, p_max, noise):
    """core.mapping.map_irc then core.access.irc_sic_decoding's signatures, on rows, with
    their arithmetic: ``action`` (B, N (M + 1)), ``gains`` (B, N, M). Returns the power matrix
    (B, N, M) watts and ``h = sqrt(p g / noise)`` (B, N, M)."""
    b = action.shape[0]
    power = np.zeros((b, n, m))
    h = np.zeros((b, n, m))
    weights = np.empty(m)
    for r in range(b):
        for i in range(n):
            at = i * (m + 1)
            for c in range(m):
                weights[c] = (_clamp(np.float64(action[r, at + c])) + 1.0) / 2.0
            total = _np_sum(weights, m, m)
            if not total > 0:
                continue  # numpy.divide's where: the shares stay 0
            scale = p_max * ((_clamp(np.float64(action[r, at + m])) + 1.0) / 2.0)
            for c in range(m):
                p = (weights[c] / total) * scale
                power[r, i, c] = p
                h[r, i, c] = math.sqrt(p * gains[r, i, c] / noise)
    return power, h


@njit(cache=True, nogil=True)
def _ranked(action, key):
    """Indices of the row ``action`` (N,) by decreasing value, ties to the lower index (numpy's
    stable argsort of ``-action``); ``key`` (N,) scratch."""
    for i in range(action.size):
        key[i] = -np.float64(action[i])
    return np.argsort(key, kind="mergesort")


@njit(cache=True, nogil=True)
def map_oma(action, n_channels):
    """core.mapping.map_oma's channels on rows: ``action`` (B, N); the top min(M, N) entries
    (ties: lower index) get channels 0.. in that order. Returns channel (B, N) int64, -1 =
    none."""
    b, n = action.shape
    channel = np.full((b, n), -1, dtype=np.int64)
    key = np.empty(n)
    for r in range(b):
        ranked = _ranked(action[r], key)
        for c in range(min(n_channels, n)):
            channel[r, ranked[c]] = c
    return channel


@njit(cache=True, nogil=True)
def oma_eps(gains, channel, snr_scale, radio):
    """core.access.oma_decoding's step errors on rows: ``gains`` (B, N, M), ``channel`` (B, N)
    (-1 = none), each scheduled sensor decoded alone at SNR ``gains * snr_scale`` (``p_max /
    noise``); 1 where not scheduled. Returns (B, N)."""
    b, n = channel.shape
    eps = np.ones((b, n))
    for r in range(b):
        for i in range(n):
            if channel[r, i] >= 0:
                eps[r, i] = bler(gains[r, i, channel[r, i]] * snr_scale, *radio)
    return eps


@njit(cache=True, nogil=True)
def oma_delivery(action, gains, n_channels, snr_scale, radio, uniforms):
    """The env's Scenario-1 slot (the paper's sort mapping, OMA decoding, the draws) in one
    call: ``action`` (B, N); the top min(M, N) entries (ties: lower index) get channels
    0.. in that order, each decoded alone at SNR ``gains * snr_scale`` (``p_max / noise``);
    delivered (B, N) bool iff ``uniforms >= eps``, the numbers of core.mapping.map_oma,
    core.access.oma_decoding and sample_delivery."""
    b, n = action.shape
    delivered = np.zeros((b, n), dtype=np.bool_)
    key = np.empty(n)
    for r in range(b):
        ranked = _ranked(action[r], key)
        for c in range(min(n_channels, n)):
            i = ranked[c]
            eps = bler(gains[r, i, c] * snr_scale, *radio)
            delivered[r, i] = uniforms[r, i] >= eps
    return delivered


@njit(cache=True, nogil=True)
def _np_sum_sparse(pos, val, count, length):
    """:func:`_np_sum` of a length-``length`` array that is zero but at the ``count``
    ascending positions ``pos`` (values ``val``), without visiting the zeros: numpy's lanes
    (position mod 8 below the last full block of 8, then the tail in order) take the same
    values in the same order, and adding a zero changes no sum of non-negative terms.
    ``length`` up to 128 (above it numpy splits in halves: use :func:`_np_sum`)."""
    if length < 8:
        res = 0.0
        for i in range(count):
            res += val[i]
        return res
    r0 = r1 = r2 = r3 = r4 = r5 = r6 = r7 = 0.0
    blocks = length - length % 8
    i = 0
    while i < count and pos[i] < blocks:
        lane = pos[i] % 8
        if lane == 0:
            r0 += val[i]
        elif lane == 1:
            r1 += val[i]
        elif lane == 2:
            r2 += val[i]
        elif lane == 3:
            r3 += val[i]
        elif lane == 4:
            r4 += val[i]
        elif lane == 5:
            r5 += val[i]
        elif lane == 6:
            r6 += val[i]
        else:
            r7 += val[i]
        i += 1
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < count:
        res += val[i]
        i += 1
    return res


@njit(cache=True, nogil=True)
def sic_delivery(gains, channel, power, noise, radio, uniforms, unscheduled):
    """The env's Scenario-2 slot: core.access.sample_delivery of core.access.sic_decoding
    (``gains`` (B, N, M), ``channel`` (B, N) int64, ``power`` (B, N) watts, ``uniforms``
    (B, N)), in one call. Returns delivered (B, N) bool.

    The numbers of :func:`sic` then :func:`chain_delivery` (tests check it bit for bit), in
    O(N x group) per row instead of O(N^2): each sensor visits its own channel's members
    only, and the interference sums skip the zeros (:func:`_np_sum_sparse`; above 128
    sensors, :func:`sic` and :func:`chain_delivery` themselves)."""
    b, n = channel.shape
    m = gains.shape[2]
    received = np.zeros((b, n))
    for r in range(b):
        for i in range(n):
            if channel[r, i] >= 0:
                received[r, i] = gains[r, i, channel[r, i]] * power[r, i]
    if n > 128:
        step_eps, position = sic(received, channel, noise, radio)
        for r in range(b):
            for i in range(n):
                if position[r, i] < 0:
                    position[r, i] = unscheduled
        return chain_delivery(step_eps, channel, position, uniforms, unscheduled)
    delivered = np.zeros((b, n), dtype=np.bool_)
    start = np.empty(m + 1, dtype=np.int64)
    members = np.empty(n, dtype=np.int64)  # by channel, ascending index within a channel
    fill = np.empty(m, dtype=np.int64)
    pos = np.empty(n, dtype=np.int64)
    val = np.empty(n)
    position = np.empty(n, dtype=np.int64)
    ok = np.empty(n, dtype=np.bool_)
    for r in range(b):
        rx, ch = received[r], channel[r]
        start[:] = 0
        for i in range(n):
            if rx[i] > 0:  # scheduled: a channel and power
                start[ch[i] + 1] += 1
        for c in range(m):
            start[c + 1] += start[c]
            fill[c] = start[c]
        for i in range(n):
            if rx[i] > 0:
                members[fill[ch[i]]] = i
                fill[ch[i]] += 1
        for i in range(n):
            ok[i] = False
            if not rx[i] > 0:
                continue
            c = ch[i]
            before, count = 0, 0
            for t in range(start[c], start[c + 1]):
                j = members[t]
                if j == i:
                    continue
                if rx[j] > rx[i] or (rx[j] == rx[i] and j < i):
                    before += 1
                else:  # decoded later: interferes
                    pos[count] = j
                    val[count] = rx[j]
                    count += 1
            position[i] = before
            eps = bler(rx[i] / (_np_sum_sparse(pos, val, count, n) + noise), *radio)
            ok[i] = uniforms[r, i] >= eps
        for i in range(n):
            if not ok[i]:
                continue
            c = ch[i]
            good = True
            for t in range(start[c], start[c + 1]):
                j = members[t]
                if not ok[j] and position[j] <= position[i]:
                    good = False
                    break
            delivered[r, i] = good
    return delivered


@njit(cache=True, nogil=True)
def plan_start(weight, csi, cap, allowed, n_levels, noise, radio, tie):
    """core.packing.plan up to the assignment's solver, in one call: :func:`pack` of the
    levels ``cap / 2^k`` (k < ``n_levels``) and the assignment's values (core.packing.assign's,
    relative to the row's largest and rounded to 9 decimals, with its arithmetic).

    ``weight`` (B, N) >= 0, ``csi`` (B, N, M), ``cap`` (B, N) watts, ``allowed`` (B, N, M)
    bool, ``radio`` as :func:`_group_value` has it. Returns the packing's channel (B, N) int64
    (-1 = none) and power (B, N) watts, and the values (B, N, M) for the solver."""
    b, n, m = csi.shape
    levels = np.empty((b, n, n_levels))
    for r in range(b):
        for i in range(n):
            for k in range(n_levels):
                levels[r, i, k] = cap[r, i] / 2.0**k
    order = np.empty((b, n), dtype=np.int64)
    for r in range(b):
        order[r] = np.argsort(-weight[r], kind="mergesort")  # stable: ties to the lower index
    channel, power = pack(weight, csi, levels, allowed, order, noise, radio, tie)
    value = np.zeros((b, n, m))
    for r in range(b):
        top = -np.inf
        for i in range(n):
            snr_scale = cap[r, i] / noise
            for c in range(m):
                ok = 1.0 - bler(csi[r, i, c] * snr_scale, *radio)
                v = weight[r, i] * ok if allowed[r, i, c] else 0.0
                value[r, i, c] = v
                if v > top or math.isnan(v):
                    top = v
        for i in range(n):
            for c in range(m):
                if top > 0:
                    value[r, i, c] = np.rint(value[r, i, c] / top * 1e9) / 1e9
                else:
                    value[r, i, c] = 0.0
    return channel, power, value


@njit(cache=True, nogil=True)
def plan_finish(scenario, weight, csi, cap, allowed, channel, power, oma, noise, radio, sure,
                refresh_above, inverse_below, irc_tie, tie, unscheduled):
    """core.packing.plan after the solver, in one call: both plans (the packing ``channel``,
    ``power`` (B, N); the assignment ``oma`` (B, N), at ``cap``) decoded exactly under
    ``scenario`` (2: :func:`sic`, 3: :func:`irc_sic` with ``sure`` .. ``irc_tie`` as
    core.access has them) and the one delivering the larger weight kept (near-ties within
    ``tie``: the packing). ``oma`` is the solver's channel per sensor (-1 = none), pairs not
    ``allowed`` (B, N, M) dropped here. Returns channel (B, N), power (B, N) watts, the
    failure probabilities (B, N) of the kept plans and, in scenario 3, their power matrices
    (B, N, M) watts (else (B, N, 0))."""
    b, n, m = csi.shape
    both_channel = np.empty((2 * b, n), dtype=np.int64)
    both_power = np.zeros((2 * b, n))
    for r in range(b):
        for i in range(n):
            both_channel[r, i] = channel[r, i]
            both_power[r, i] = power[r, i]
            c = oma[r, i] if oma[r, i] >= 0 and allowed[r, i, oma[r, i]] else -1
            both_channel[b + r, i] = c
            both_power[b + r, i] = cap[r, i] if c >= 0 else 0.0
    if scenario == 2:
        received = np.zeros((2 * b, n))
        for r in range(2 * b):
            for i in range(n):
                c = both_channel[r, i]
                if c >= 0:
                    received[r, i] = csi[r % b, i, c] * both_power[r, i]
        step_eps, order = sic(received, both_channel, noise, radio)
        for r in range(2 * b):
            for i in range(n):
                if order[r, i] < 0:
                    order[r, i] = unscheduled
        failure = chain_failure(step_eps, both_channel, order, unscheduled)
    else:
        h = np.zeros((2 * b, n, m))
        for r in range(2 * b):
            for i in range(n):
                c = both_channel[r, i]
                if c >= 0:
                    h[r, i, c] = math.sqrt(both_power[r, i] * csi[r % b, i, c] / noise)
        step_eps, order = irc_sic(h, radio, sure, refresh_above, inverse_below, irc_tie,
                                  unscheduled)
        failure = chain_failure(step_eps, np.zeros((2 * b, n), dtype=np.int64), order,
                                unscheduled)
    out_channel = np.empty((b, n), dtype=np.int64)
    out_power = np.empty((b, n))
    out_failure = np.empty((b, n))
    matrix = np.zeros((b, n, m if scenario == 3 else 0))
    terms = np.empty(n)
    for r in range(b):
        for i in range(n):
            terms[i] = (1.0 - failure[r, i]) * weight[r, i]
        packed = _np_sum(terms, n, n)
        for i in range(n):
            terms[i] = (1.0 - failure[b + r, i]) * weight[r, i]
        use_oma = _np_sum(terms, n, n) > packed + tie * abs(packed)
        src = b + r if use_oma else r
        for i in range(n):
            out_channel[r, i] = both_channel[src, i]
            out_power[r, i] = both_power[src, i]
            out_failure[r, i] = failure[src, i]
            if scenario == 3 and out_channel[r, i] >= 0:
                matrix[r, i, out_channel[r, i]] = out_power[r, i]
    return out_channel, out_power, out_failure, matrix


@njit(cache=True, nogil=True)
def _expected_row(table, aoi, failure, terms):
    """One state's ``sum_n (1 - q_n) J_n(1) + q_n J_n(tau_n + 1)`` (the second term 0 where
    q_n = 0, even for an overflowed cost), numpy's summation order; ``terms`` (N,) scratch."""
    n = aoi.shape[0]
    for i in range(n):
        q = failure[i]
        terms[i] = (1.0 - q) * table[i, 1] + (q * table[i, aoi[i] + 1] if q > 0 else 0.0)
    return _np_sum(terms, n, n)


@njit(cache=True, nogil=True)
def expected_cost(table, aoi, failure):
    """core.plant.CostTable.expected_next on rows: ``table`` (N, T) the costs J_n(tau),
    ``aoi`` (B, N) int64 with ``aoi + 1 < T``, ``failure`` (B, N). Returns (B,)
    ``sum_n (1 - q_n) J_n(1) + q_n J_n(tau_n + 1)`` (the second term 0 where q_n = 0, even
    for an overflowed cost), numpy's summation order."""
    b, n = aoi.shape
    out = np.empty(b)
    terms = np.empty(n)
    for r in range(b):
        out[r] = _expected_row(table, aoi[r], failure[r], terms)
    return out


@njit(cache=True, nogil=True)
def raised_rows(weight, sensors):
    """core.mapping.raised_first on rows: ``weight`` (B, N), ``sensors`` (B, C) int64.
    Returns (B, C, N): row c of state b is ``weight[b]`` with sensor ``sensors[b, c]`` raised
    to ``2 max(weight[b]) + 1`` (numpy's max: a NaN wins), unchanged where it is -1."""
    b, n = weight.shape
    c = sensors.shape[1]
    out = np.empty((b, c, n))
    for r in range(b):
        top = weight[r, 0]
        for i in range(1, n):
            if weight[r, i] > top or math.isnan(weight[r, i]):
                top = weight[r, i]
        for j in range(c):
            out[r, j] = weight[r]
            if sensors[r, j] >= 0:
                out[r, j, sensors[r, j]] = 2.0 * top + 1.0
    return out


@njit(cache=True, nogil=True)
def top_choices(score, k):
    """core.mapping.map_choice's candidates: per row of ``score`` (B, N), -1 (the greedy's
    own plan) then the ``k`` highest-scored sensors, highest first (ties: the lower index).
    Returns (B, k + 1) int64."""
    b = score.shape[0]
    out = np.empty((b, k + 1), dtype=np.int64)
    for r in range(b):
        out[r, 0] = -1
        out[r, 1:] = np.argsort(-score[r], kind="mergesort")[:k]
    return out


@njit(cache=True, nogil=True)
def keep_least(table, aoi, channel, power, failure, matrix):
    """core.mapping.best_choice's pick: of each state's C candidate plans (rows ``b C`` ..
    ``b C + C - 1`` of ``channel``, ``power``, ``failure`` (B C, N) and ``matrix`` (B C, N,
    M')), the first of least expected cost (:func:`expected_cost`'s, ``table`` and ``aoi``
    (B, N) int64 as there; numpy's argmin: a NaN wins). Returns the costs (B, C) and the kept
    rows' channel, power, failure (B, N) and matrix (B, N, M')."""
    b, n = aoi.shape
    c = channel.shape[0] // b
    cost = np.empty((b, c))
    terms = np.empty(n)
    kept_channel = np.empty((b, n), dtype=np.int64)
    kept_power = np.empty((b, n))
    kept_failure = np.empty((b, n))
    kept_matrix = np.empty((b, n, matrix.shape[2]))
    for r in range(b):
        best = 0
        for j in range(c):
            cost[r, j] = _expected_row(table, aoi[r], failure[r * c + j], terms)
            if not math.isnan(cost[r, best]) and (math.isnan(cost[r, j])
                                                   or cost[r, j] < cost[r, best]):
                best = j
        row = r * c + best
        kept_channel[r] = channel[row]
        kept_power[r] = power[row]
        kept_failure[r] = failure[row]
        kept_matrix[r] = matrix[row]
    return cost, kept_channel, kept_power, kept_failure, kept_matrix


def warm() -> None:
    """Compile (first run after a change: about a minute) or load from the cache (about a
    second) every kernel, on tiny inputs, so that no decision pays for it; ``python -m
    core.kernels`` does this once after an install."""
    radio = bler_args(200, 2.0)
    one = np.ones((1, 2, 1))
    pack(np.ones((1, 2)), one, one, np.ones((1, 2, 1), dtype=np.bool_),
         np.zeros((1, 2), dtype=np.int64), 1.0, radio, 1e-9)
    unscheduled = np.iinfo(np.int64).max
    sure = (*below_band(200.0, 2.0, 1e-20), 1e-20)
    for gain in (1.0, 1e30):  # both sides of the inverse/SVD switch
        step_eps, order = irc_sic(gain * one, radio, sure, 1e3, 1e10, 1e-9, unscheduled)
    chain = np.zeros((1, 2), dtype=np.int64)
    chain_failure(step_eps, chain, order, unscheduled)
    chain_delivery(step_eps, chain, order, np.zeros((1, 2)), unscheduled)
    sic(np.ones((1, 2)), chain, 1.0, radio)
    for action in (np.zeros((1, 4), dtype=np.float32), np.zeros((1, 4))):
        channel, power = map_sic_proposed(action, 2, 1, 1, 1.0)
        sic_delivery(one, channel, power, 1.0, radio, np.zeros((1, 2)), unscheduled)
        irc_signatures(action, one, 2, 1, 1.0, 1.0)
        oma_delivery(np.ascontiguousarray(action[:, :2]), one, 1, 1.0, radio, np.zeros((1, 2)))
    map_oma(np.zeros((1, 2)), 1)
    oma_eps(one, np.zeros((1, 2), dtype=np.int64), 1.0, radio)
    expected_cost(np.ones((2, 3)), np.ones((1, 2), dtype=np.int64), np.zeros((1, 2)))
    allowed = np.ones((1, 2, 1), dtype=np.bool_)
    for scenario in (2, 3):
        channel, power, _ = plan_start(np.ones((1, 2)), one, np.ones((1, 2)), allowed, 2, 1.0,
                                       radio, 1e-9)
        plan_finish(scenario, np.ones((1, 2)), one, np.ones((1, 2)), allowed, channel, power,
                    channel,
                    1.0, radio, sure, 1e3, 1e10, 1e-9, 1e-9, unscheduled)
    raised = raised_rows(np.ones((1, 2)), top_choices(np.ones((1, 2)), 1))
    keep_least(np.ones((2, 3)), np.ones((1, 2), dtype=np.int64),
               np.zeros((2, 2), dtype=np.int64), raised[0], raised[0], np.zeros((2, 2, 0)))
    levels = np.zeros((1, 2), dtype=np.int64)
    outcomes = np.zeros(4, dtype=np.int64)
    markov_step(levels, np.zeros((1, 2)), np.zeros(2), outcomes, levels[0], 1, np.ones(1),
                levels, np.zeros((1, 2)))
    rows = np.zeros((2, 2), dtype=np.int64)
    markov_step(rows, np.zeros((2, 3, 2))[:, 1], np.zeros(2), outcomes, rows[0], 1,
                np.ones(1), rows, np.zeros((2, 2)))  # the draws as a (strided) view of a block


def c_array(x, dtype=np.float64) -> np.ndarray:
    """``x`` as the kernels' compiled argument type: C-contiguous, writeable, ``dtype`` (a
    read-only view, e.g. from numpy.broadcast_to, would be a type of its own and compile
    anew at its first decision)."""
    x = np.asarray(x)
    if x.dtype == dtype and x.flags.c_contiguous and x.flags.writeable:
        return x
    return np.array(x, dtype=dtype, order="C")  # a copy


if __name__ == "__main__":
    warm()
