"""Compiled loops (numba) behind core.packing and core.access: one row at a time, no tensors.

The numpy versions these replace (kept in tests/oracles.py) built every candidate as a slice of
a (B, M, L, k, k) tensor, or ran one Python-level round of numpy calls per decoding step; here
each row is a plain loop over its own sensors, with memory linear in the batch.

Where a kernel must return the bits of its numpy version (the packing: its ``rise > 0`` and
near-tie tests see rounding), it does the same arithmetic in the same order: the same libm
``log1p``/``expm1``, scipy's own ``ndtr`` (called through its C entry point), and numpy's
summation order (:func:`_np_sum`). Compiled code is cached next to this file
(``cache=True``), so only the first process after a change compiles.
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


@njit(cache=True)
def _np_sum(a, n):
    """``numpy.add.reduce(a[:n])`` bit for bit: numpy's pairwise summation of a contiguous
    run (sequential below 8 terms, 8 accumulators up to 128, halves above)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return res
    if n <= 128:
        r0, r1, r2, r3, r4, r5, r6, r7 = a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]
        i = 8
        while i < n - n % 8:
            r0 += a[i]
            r1 += a[i + 1]
            r2 += a[i + 2]
            r3 += a[i + 3]
            r4 += a[i + 4]
            r5 += a[i + 5]
            r6 += a[i + 6]
            r7 += a[i + 7]
            i += 8
        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        while i < n:
            res += a[i]
            i += 1
        return res
    half = n // 2
    half -= half % 8
    return _np_sum(a, half) + _np_sum(a[half:], n - half)


@functools.cache
def saturation(blocklength: float, rate: float) -> tuple[float, float]:
    """SINRs ``(low, high)``: core.bler.block_error_rate is exactly 1 at or below ``low`` and
    exactly 0 at or above ``high`` (each edge found by bisection on it, then moved 1e-6 into
    the saturated side, far beyond any rounding wiggle), so :func:`bler` skips its libm calls
    there: most SINRs of the paper's channels are."""
    def eps(s):
        return float(block_error_rate(s, blocklength, rate))

    mid = 2.0**rate - 1.0  # eps = 1/2
    high = mid
    while eps(high) > 0.0:
        high *= 2.0
    below = mid
    for _ in range(200):
        if (nxt := 0.5 * (below + high)) in (below, high):
            break
        below, high = (below, nxt) if eps(nxt) == 0.0 else (nxt, high)
    low = mid
    while low > 0.0 and eps(low) < 1.0:
        low *= 0.5
    above = mid
    for _ in range(200):
        if low == 0.0 or (nxt := 0.5 * (low + above)) in (low, above):
            break
        low, above = (nxt, above) if eps(nxt) == 1.0 else (low, nxt)
    return low * (1.0 - 1e-6), high * (1.0 + 1e-6)


@njit(cache=True)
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


@njit(cache=True)
def _group_value(rx, w, k, noise, radio, log_ok, terms, scratch):
    """``sum_i (1 - f_i) w_i`` of one channel's SIC group: ``rx``, ``w`` (k,) received powers
    (watts; 0 = empty slot) and weights in sensor order. The arithmetic of the numpy packing
    (tests/oracles.py ``pack_v1``): masked length-k sums in slot order. ``radio`` is
    ``(blocklength, rate, low, high)`` (:func:`bler`'s arguments)."""
    for i in range(k):
        if rx[i] > 0:
            for j in range(k):  # j decoded after i (weaker; ties: higher index) interferes
                later = rx[j] < rx[i] or (rx[j] == rx[i] and j > i)
                scratch[j] = rx[j] if later else 0.0
            eps = bler(rx[i] / (_np_sum(scratch, k) + noise), *radio)
            log_ok[i] = math.log1p(-eps)
        else:
            log_ok[i] = 0.0
    for i in range(k):
        if rx[i] > 0:
            for j in range(k):  # j decoded no later than i
                first = rx[j] > rx[i] or (rx[j] == rx[i] and j <= i)
                scratch[j] = log_ok[j] if first else 0.0
            terms[i] = (1.0 - (0.0 - math.expm1(_np_sum(scratch, k)))) * w[i]
        else:
            terms[i] = (1.0 - 1.0) * w[i]
    return _np_sum(terms, k)


@njit(cache=True)
def pack(weight, csi, levels, allowed, order, noise, radio, tie):
    """core.packing.pack on arrays: ``weight`` (B, N), ``csi`` (B, N, M), ``levels`` (B, N, L)
    watts, ``allowed`` (B, N, M) bool, ``order`` (B, N) the visiting order (decreasing weight,
    stable), ``radio`` as :func:`_group_value` has it. Returns channel (B, N) int64 (-1 = none) and power (B, N) watts.

    Candidate groups are padded to the batch's largest group + 1, as the numpy version's
    (B, M, L, k) tensors were, because numpy's summation order depends on that length.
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
    largest = 0
    for rank in range(n):
        k = largest + 1
        for r in range(b):
            s = order[r, rank]
            for c in range(m):
                if not allowed[r, s, c]:
                    for lvl in range(n_levels):
                        rise[c * n_levels + lvl] = -np.inf
                    continue
                _candidate(members[r, c], received[r, c], s, k, n, weight[r], ids, rx, w)
                at = _slot_of(members[r, c], s, k)
                for lvl in range(n_levels):
                    rx[at] = csi[r, s, c] * levels[r, s, lvl]
                    rise[c * n_levels + lvl] = (_group_value(rx, w, k, noise, radio, log_ok, terms,
                                                             scratch) - value[r, c])
            top = rise[0]
            for i in range(1, rise.size):  # numpy's max: a NaN wins
                if rise[i] > top or math.isnan(rise[i]):
                    top = rise[i]
            threshold = top - tie * weight[r, s]
            best = 0
            for i in range(rise.size):
                if rise[i] >= threshold:
                    best = i
                    break
            if not rise[best] > 0:
                continue
            c, lvl = best // n_levels, best % n_levels
            _candidate(members[r, c], received[r, c], s, k, n, weight[r], ids, rx, w)
            rx[_slot_of(members[r, c], s, k)] = csi[r, s, c] * levels[r, s, lvl]
            members[r, c, :k] = ids[:k]
            received[r, c, :k] = rx[:k]
            count[r, c] += 1
            value[r, c] += rise[best]
            channel[r, s] = c
            power[r, s] = levels[r, s, lvl]
        largest = count.max()
    return channel, power


@njit(cache=True)
def _slot_of(members, s, k):
    """Where sensor ``s`` goes in a group's first k - 1 slots (ids ascending)."""
    at = 0
    for i in range(k - 1):
        if members[i] < s:
            at += 1
    return at


@njit(cache=True)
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


def radio_args(radio) -> tuple[float, float, float, float]:
    """``(blocklength, rate, low, high)`` of a radio (a core.spec.Radio), :func:`bler`'s."""
    blocklength, rate = float(radio.blocklength), float(radio.rate)
    return (blocklength, rate, *saturation(blocklength, rate))
