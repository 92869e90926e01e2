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

import numpy as np
from scipy.optimize import linear_sum_assignment

from core import access, kernels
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
    :func:`core.access.sic_decoding` on one channel, with its arithmetic (the compiled loop
    :func:`core.kernels.pack`; tests/oracles.py ``pack_v2`` is the numpy version it equals
    bit for bit). Memory O(B N M).
    """
    weight, csi, levels = (kernels.c_array(x) for x in (weight, csi, power_levels))
    allowed = kernels.c_array(np.broadcast_to(True if allowed is None else allowed, csi.shape),
                              bool)
    # (B, N) the visiting order: heaviest first (ties: lower index)
    order = kernels.c_array(np.argsort(-weight, axis=-1, kind="stable"), np.int64)
    return kernels.pack(weight, csi, levels, allowed, order, float(radio.noise_w),
                        kernels.bler_args(radio.blocklength, radio.rate), TIE)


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

    Two compiled calls (:func:`core.kernels.plan_start`: the packing and the assignment's
    values; :func:`core.kernels.plan_finish`: both plans decoded, the better kept) around
    scipy's assignment solver, the numbers of the composition of :func:`pack`,
    :func:`assign` and :func:`plan_failure` it replaces (tests/oracles.py ``plan_v2``).
    """
    weight, csi = kernels.c_array(weight), kernels.c_array(csi)
    cap = kernels.c_array(np.broadcast_to(np.asarray(cap, dtype=np.float64), weight.shape))
    allowed = kernels.c_array(np.broadcast_to(True if allowed is None else allowed, csi.shape),
                              bool)
    chosen = plan_rows(scenario, weight, csi, cap, allowed, radio, levels)
    return chosen[:3] if with_failure else chosen[:2]


def plan_rows(scenario: int, weight, csi, cap, allowed, radio, levels: int = POWER_LEVELS):
    """:func:`plan` with its failure probabilities, on arrays already in the kernels' types
    (``weight``, ``cap`` (B, N) and ``csi`` (B, N, M) float64, ``allowed`` (B, N, M) bool, all
    C-contiguous): no conversions, no checks (the hot path of the ``pack`` mapping and the
    greedy, whose own arrays are valid by construction). Returns channel, power, failure
    (B, N) and, in scenario 3, the power matrices (B, N, M) (else (B, N, 0))."""
    noise = radio.noise_w
    radio_args = kernels.bler_args(radio.blocklength, radio.rate)
    channel, power, value = kernels.plan_start(weight, csi, cap, allowed, levels, noise,
                                               radio_args, TIE)
    oma = np.full(weight.shape, -1, dtype=np.int64)
    for row, v in zip(oma, value):
        sensors, channels = linear_sum_assignment(v, maximize=True)
        row[sensors] = channels  # pairs not allowed are dropped by plan_finish
    return kernels.plan_finish(scenario, weight, csi, cap, allowed, channel, power, oma, noise,
                               radio_args, *access.irc_constants(radio_args), access._TIE, TIE,
                               access.UNSCHEDULED)
