"""Single-channel plans for NOMA: sequential SIC packing, or the OMA assignment.

The model-based core of the Scenario-2/3 greedy (``core.policies``) and of the learned
``pack`` mapping (``core.mapping``), so that the two are one rule: :func:`pack` visits sensors
in decreasing ``weight`` and puts each on the (channel, power level) that raises its channel's
SIC-group value ``sum_k (1 - f_k) w_k`` the most, if it raises it at all (``f_k`` the exact
failure probabilities of the group's single-channel SIC decoder, so a sensor is only added
where the packets already there still pay off); :func:`plan` takes that packing or the best
one-sensor-per-channel assignment, whichever delivers the larger expected weight under the
scenario's own decoder.
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.optimize import linear_sum_assignment

from core.access import irc_sic_decoding, sic_decoding
from core.bler import block_error_rate

POWER_LEVELS = 4  # plan: power levels cap / 2^k, k < this, tried per inserted sensor

TIE = 1e-9  # rises (values) within this fraction of the weight (value) are ties


def pack(weight, csi, power_levels, radio, allowed=None):
    """Pack a batch of slots.

    Parameters
    ----------
    weight : (B, N) float >= 0
        Value of delivering each sensor's packet now; sensors are visited in decreasing
        weight (ties: lower index). A sensor of weight 0 is never scheduled.
    csi : (B, N, M) float
        Channel power gains.
    power_levels : (B, N, L) float
        Candidate transmit powers of each sensor, watts. Ties (within ``TIE`` of the sensor's
        weight) go to the lower channel, then the lower level index.
    radio : anything with ``noise_w``, ``blocklength`` and ``rate`` (a core.spec.Radio).
    allowed : (B, N, M) bool or None
        Channels each sensor may use (None: all).

    Returns
    -------
    channel : (B, N) int, -1 = not scheduled.
    power : (B, N) float, watts; 0 where not scheduled.

    Each channel's group is kept in sensor order (the decoder's tie rule), so a candidate
    group is the group with the new sensor slotted in; its failure probabilities are those of
    :func:`core.access.sic_decoding` on one channel, computed by :func:`_group_failure`.
    """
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
        best = np.argmax(flat >= top - TIE * weight[rows, sensor][:, None], axis=-1)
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
    channel, with its arithmetic (the same sums in the same order, so the same bits) and
    without its general checks and masks (tests/test_packing.py compares the two)."""
    eye, lower = _masks(rx.shape[-1])
    sent = rx > 0
    rx_j, rx_n = rx[..., None, :], rx[..., :, None]
    # [n, j]: j is decoded before n (stronger; ties: lower index), or j is n. An empty j (rx 0)
    # is never before a sent n, and rows of empty n are masked out at the end.
    first = np.where(lower, rx_j >= rx_n, rx_j > rx_n) | eye
    sinr = rx / (np.where(first, 0.0, rx_j).sum(-1) + noise)  # the later ones interfere
    eps = block_error_rate(sinr, blocklength, rate)  # exactly 1 where empty (sinr 0)
    with np.errstate(divide="ignore"):
        log_ok = np.where(sent, np.log1p(-eps), 0.0)
    total = np.where(first, log_ok[..., None, :], 0.0).sum(-1)
    return np.where(sent, 0.0 - np.expm1(total), 1.0)


@functools.cache
def _masks(k: int) -> tuple[np.ndarray, np.ndarray]:
    """(k, k) bool: the identity, and ``[n, j] = j < n``."""
    return np.eye(k, dtype=bool), np.tri(k, k, -1, bool)


def assign(weight, csi, cap, radio, allowed=None):
    """Best one-sensor-per-channel assignment of the allowed pairs at power ``cap`` (B, N):
    maximises ``sum w_n (1 - eps(g_nm cap_n / noise))``; returns channel (B, N), -1 = none."""
    ok = 1.0 - block_error_rate(csi * (cap / radio.noise_w)[..., None], radio.blocklength,
                                radio.rate)
    value = weight[..., None] * ok
    if allowed is not None:
        value = np.where(allowed, value, 0.0)
    # Relative to the row's largest value and rounded, so that near-equal assignments are
    # equal and the solver breaks the tie the same way whatever the scale of the weights.
    top = value.max((-2, -1), keepdims=True)
    value = np.round(np.divide(value, top, out=np.zeros_like(value), where=top > 0), 9)
    channel = np.full(weight.shape, -1, dtype=np.int64)
    for row, v, a in zip(channel, value, np.ones_like(value, bool) if allowed is None else allowed):
        sensors, channels = linear_sum_assignment(v, maximize=True)
        keep = a[sensors, channels]
        row[sensors[keep]] = channels[keep]
    return channel


def power_matrix(channel, power, n_channels: int) -> np.ndarray:
    """One channel per sensor (``channel``, ``power`` (..., N)) as a (..., N, M) power matrix."""
    channel = np.asarray(channel)
    onehot = (channel[..., None] == np.arange(n_channels)) & (channel[..., None] >= 0)
    return np.where(onehot, np.asarray(power, dtype=np.float64)[..., None], 0.0)


def expected_delivery(scenario: int, weight, csi, channel, power, radio) -> np.ndarray:
    """(B,) ``sum_n w_n (1 - f_n)`` of a one-channel-per-sensor plan under scenario 2 or 3."""
    return ((1.0 - plan_failure(scenario, csi, channel, power, radio)) * weight).sum(-1)


def plan_failure(scenario: int, csi, channel, power, radio) -> np.ndarray:
    """(B, N) exact failure probabilities of a one-channel-per-sensor plan under scenario 2
    (:func:`core.access.sic_decoding`) or 3 (:func:`core.access.irc_sic_decoding`)."""
    args = (radio.noise_w, radio.blocklength, radio.rate)
    if scenario == 2:
        return sic_decoding(csi, channel, power, *args).failure()
    return irc_sic_decoding(csi, power_matrix(channel, power, csi.shape[-1]), *args).failure()


def plan(scenario: int, weight, csi, cap, radio, allowed=None, levels: int = POWER_LEVELS,
         with_failure: bool = False):
    """The better of :func:`pack` (power levels ``cap / 2^k``, k < ``levels``) and
    :func:`assign` (at ``cap``), per batch row, by :func:`expected_delivery`.

    ``weight`` (B, N) >= 0, ``csi`` (B, N, M), ``cap`` (B, N) watts, ``allowed`` (B, N, M)
    bool or None. Returns channel (B, N) (-1 = none) and power (B, N) watts; with
    ``with_failure``, also the plan's exact failure probabilities (B, N) (those of
    :func:`plan_failure`, computed here anyway to compare the two plans).
    """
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
