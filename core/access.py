"""Exact decoding failure probabilities of the three multiple-access schemes.

Every function here takes any leading batch shape ``...``. Decoding is described by a
:class:`Decoding`: the error probability of each sensor's own decoding step and the chain that
step sits in. A sensor's packet is delivered iff its own step and every earlier step of its
chain succeed, so its failure probability is ``1 - prod_{j <= n in chain} (1 - eps_j)``
(computed in the log domain). The same structure drives sampling in the simulator
(:func:`sample_delivery`), so probabilities and draws can never disagree.

Scenario 1 (OMA): each sensor is a chain of its own. Scenario 2 (NOMA + SIC): one chain per
channel, in decreasing received power (ties: lower index). Scenario 3 (IRC + multi-round SIC):
one chain over all sensors, in the order the multi-round decoder picks them.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from core import kernels

UNSCHEDULED = np.iinfo(np.int64).max  # order key of a sensor that is never decoded


class Decoding(NamedTuple):
    """How one slot's packets are decoded.

    Attributes
    ----------
    step_eps : (..., N) float
        Error probability of sensor n's own decoding step given all earlier steps of its chain
        succeeded; 1 for a sensor that is not scheduled.
    chain : (..., N) int
        Chain id of each sensor (sensors in different chains decode independently).
    order : (..., N) int
        Position in its chain; ``UNSCHEDULED`` for a sensor that is not decoded at all.
    """

    step_eps: np.ndarray
    chain: np.ndarray
    order: np.ndarray
    solo: bool = False  # every sensor is a chain of its own (OMA): no N x N masks needed

    def _rows(self):
        """step_eps, chain, order as contiguous (rows, N) arrays, the kernels' layout."""
        n = self.order.shape[-1]
        return tuple(kernels.c_array(np.reshape(x, (-1, n)), dtype) for x, dtype in (
            (self.step_eps, np.float64), (self.chain, np.int64), (self.order, np.int64)))

    def failure(self) -> np.ndarray:
        """(..., N) exact probability that sensor n's packet is not delivered: 1 minus the
        product of ``1 - eps`` over its chain's steps up to its own (in the log domain)."""
        scheduled = self.order != UNSCHEDULED
        if self.solo:
            return np.where(scheduled, self.step_eps, 1.0)
        return kernels.chain_failure(*self._rows(), UNSCHEDULED).reshape(self.order.shape)


def sample_delivery(decoding: Decoding, uniforms: np.ndarray) -> np.ndarray:
    """Draw the outcome of every decoding step and return who was delivered.

    Parameters
    ----------
    decoding : Decoding with batch shape (...,) and N sensors.
    uniforms : (..., N) float in [0, 1)
        One draw per sensor's step (step n succeeds iff ``u_n >= eps_n``). Drawing them
        whatever the allocation keeps common random numbers across policies.

    Returns
    -------
    (..., N) bool, True where the packet was decoded.
    """
    if decoding.solo:
        return (uniforms >= decoding.step_eps) & (decoding.order != UNSCHEDULED)
    u = kernels.c_array(np.reshape(uniforms, (-1, decoding.order.shape[-1])))
    return kernels.chain_delivery(*decoding._rows(), u, UNSCHEDULED).reshape(
        decoding.order.shape)


def outcome_members(n_sensors: int) -> np.ndarray:
    """(2^N, N) bool: the sensors each outcome delivers, outcome ``o`` a bit mask (bit n =
    sensor n), the order of :func:`delivery_law`'s outcomes."""
    return (np.arange(2**n_sensors)[:, None] >> np.arange(n_sensors)) & 1 == 1


def delivery_law(failure: np.ndarray, chain: np.ndarray) -> np.ndarray:
    """Exact law of the delivered set of one slot.

    Parameters
    ----------
    failure : (..., N) float
        Marginal failure probability of each sensor's packet (``Decoding.failure()``; 1 if
        not scheduled).
    chain : (..., N) int
        Decoding chain of each sensor (``Decoding.chain``); chains are independent, and within
        one the failures are nested (a sensor is delivered only if every one decoded before it
        is).

    Returns
    -------
    (..., 2^N) float: ``[..., o]`` is the probability that exactly the sensors of bit mask
    ``o`` are delivered (bit n = sensor n); sums to 1.
    """
    failure = np.asarray(failure, dtype=np.float64)
    chain = np.broadcast_to(np.asarray(chain), failure.shape)
    n = failure.shape[-1]
    member = outcome_members(n)  # (O, N)
    f = failure[..., None, :]
    law = np.ones((*failure.shape[:-1], 2**n))
    for c in np.unique(chain):
        in_c = (chain == c)[..., None, :]
        top_in = np.where(in_c & member, f, 0.0).max(-1)
        low_out = np.where(in_c & ~member, f, 1.0).min(-1)
        law *= np.maximum(low_out - top_in, 0.0)
    return law


def _scheduled_gain(gains: np.ndarray, channel: np.ndarray) -> np.ndarray:
    """Power gain of each sensor on its own channel, (..., N); 0 where channel == -1."""
    # Flat indexing: the entries take_along_axis would pick, without its index grids.
    flat = gains.reshape(-1, gains.shape[-1])
    picked = flat[np.arange(flat.shape[0]), np.maximum(channel, 0).reshape(-1)]
    return np.where(channel >= 0, picked.reshape(channel.shape), 0.0)


def _check_shapes(gains, channel=None, power=None):
    gains = np.asarray(gains, dtype=np.float64)
    if gains.ndim < 2:
        raise ValueError(f"gains: expected shape (..., N, M), got {gains.shape}")
    batch_n = gains.shape[:-1]
    if channel is not None:
        channel = np.asarray(channel)
        if channel.shape != batch_n:
            raise ValueError(f"channel: expected shape {batch_n}, got {channel.shape}")
        if channel.dtype.kind not in "iu":  # numpy's integer types (not bool)
            raise ValueError(f"channel: expected integers, got {channel.dtype}")
        if channel.size and (channel.min() < -1 or channel.max() >= gains.shape[-1]):
            raise ValueError(f"channel: entries must be -1 or in [0, {gains.shape[-1] - 1}]")
    if power is not None:
        power = np.asarray(power, dtype=np.float64)
        if (power < 0).any():
            raise ValueError("power: must be >= 0")
    return gains, channel, power


def oma_decoding(gains, channel, p_max, noise, blocklength=200, rate=2.0) -> Decoding:
    """Scenario 1: a scheduled sensor transmits alone on its channel at ``p_max`` watts.

    ``gains`` (..., N, M) power gains; ``channel`` (..., N) ints, -1 = not scheduled;
    ``p_max``, ``noise`` in watts.
    """
    gains, channel, _ = _check_shapes(gains, channel)
    return Decoding(
        step_eps=_oma_eps(gains, channel, p_max / noise, blocklength, rate),
        chain=np.broadcast_to(np.arange(channel.shape[-1]), channel.shape),
        order=np.where(channel >= 0, 0, UNSCHEDULED),
        solo=True,
    )


def sic_decoding(gains, channel, power, noise, blocklength=200, rate=2.0) -> Decoding:
    """Scenario 2: per channel, SIC in decreasing received power (ties: lower index).

    ``gains`` (..., N, M); ``channel`` (..., N) ints, -1 = none; ``power`` (..., N) watts;
    ``noise`` watts. A sensor with no channel or zero power is not scheduled. The k-th
    decoded signal on a channel sees the not-yet-decoded signals there as interference.
    """
    gains, channel, power = _check_shapes(gains, channel, power)
    received = _scheduled_gain(gains, channel) * power  # (..., N) watts
    n = received.shape[-1]
    step_eps, position = kernels.sic(kernels.c_array(received.reshape(-1, n)),
                                     kernels.c_array(channel.reshape(-1, n), np.int64),
                                     float(noise), kernels.bler_args(blocklength, rate))
    return Decoding(
        step_eps=step_eps.reshape(received.shape),
        chain=channel,
        order=np.where(position >= 0, position, UNSCHEDULED).reshape(received.shape),
    )


_SURE = 1e-20  # a step this reliable cannot change any product of (1 - eps) in float64
_REFRESH_ABOVE = 1e3  # error growth of the rank-one updates above which Y is rebuilt
#: Rows whose trace of R = I + H^T H (a bound on its condition number) is below this keep
#: Y = H R^-1 with rank-one downdates (the paper's gains give 1e9 at most); the others take an
#: SVD per round, 3x slower at (50, 25) but right for any gain.
_INVERSE_BELOW = 1e10
#: SINRs this close (relative) are a tie, resolved to the lower index: the SVD does not give
#: bit-identical rows for identical signatures, and float64 SINRs carry ~1e-12 of error anyway.
_TIE = 1e-9


def irc_sic_decoding(gains, power, noise, blocklength=200, rate=2.0) -> Decoding:
    """Scenario 3: multi-round IRC + SIC over all M channels jointly.

    ``gains`` (..., N, M) power gains, used as amplitudes ``sqrt(g)``; ``power`` (..., N, M)
    watts per sensor and channel; ``noise`` watts. Signature ``h_n = sqrt(p_n * g_n)``.
    Each round decodes the remaining signal with the largest IRC SINR
    ``h_n^T (noise I + sum_{i != n remaining} h_i h_i^T)^-1 h_n`` (ties, within a relative
    ``_TIE``: lower index) and the decoder stops at the first failure.

    By the matrix inversion lemma that SINR is ``s_n / (1 - s_n)`` with
    ``s_n = h_n^T R^-1 h_n`` and ``R`` the covariance of *all* remaining signals plus noise,
    so one inverse serves every sensor of a round; where ``R`` is too ill-conditioned to
    invert (trace above ``_INVERSE_BELOW``), one SVD per round does. The rounds run row by
    row in :func:`core.kernels.irc_sic` (tests/oracles.py keeps the numpy version).
    Two exact shortcuts keep rounds few:

    - Signals whose step error is below ``_SURE`` (1e-20) are all decoded in one round:
      removing a signal only raises the others' SINR, so they would be decoded, each surely,
      before any uncertain step whatever their order, and ``1 - eps`` rounds to 1. Their
      order within the block is by decreasing SINR.
    - After an uncertain step (moderate SINR) the decoded signal leaves ``R`` by a rank-one
      update of ``Y = H R^-1``. An update loses up to ``log10(1 + SINR)`` digits, so ``Y`` is
      rebuilt exactly after a block or once the accumulated loss exceeds 3 digits (why: the
      README's "Where this departs from DESIGN.md").
    """
    gains, _, power = _check_shapes(gains, power=power)
    if power.shape != gains.shape:
        raise ValueError(f"power: expected shape {gains.shape}, got {power.shape}")
    batch = gains.shape[:-2]
    n_sensors, n_channels = gains.shape[-2:]
    # Noise units: R = I + H^T H.
    h = kernels.c_array(np.sqrt(power * gains / noise).reshape(-1, n_sensors, n_channels))
    step_eps, order = irc_sic_rows(h, kernels.bler_args(blocklength, rate))
    return Decoding(
        step_eps=step_eps.reshape(*batch, n_sensors),
        chain=np.zeros((*batch, n_sensors), dtype=np.int64),
        order=order.reshape(*batch, n_sensors),
    )


def irc_sic_rows(h, radio) -> tuple[np.ndarray, np.ndarray]:
    """:func:`irc_sic_decoding`'s rounds on signatures ``h`` (B, N, M) float64 C-contiguous in
    noise units, ``radio`` from :func:`core.kernels.bler_args`: step_eps (B, N) and order
    (B, N) int64 (no checks: for callers whose ``h`` is valid by construction)."""
    return kernels.irc_sic(h, radio, *irc_constants(radio), _TIE, UNSCHEDULED)


def irc_constants(radio) -> tuple:
    """(sure, refresh_above, inverse_below): core.kernels.irc_sic's arguments after ``radio``
    (from :func:`core.kernels.bler_args`), this module's constants."""
    return (*kernels.below_band(*radio[:2], _SURE), _SURE), _REFRESH_ABOVE, _INVERSE_BELOW


def oma_failure(gains, channel, p_max, noise, blocklength=200, rate=2.0) -> np.ndarray:
    """Scenario 1 failure probability (..., N); see :func:`oma_decoding`."""
    return oma_decoding(gains, channel, p_max, noise, blocklength, rate).failure()


def sic_failure(gains, channel, power, noise, blocklength=200, rate=2.0) -> np.ndarray:
    """Scenario 2 failure probability (..., N); see :func:`sic_decoding`."""
    return sic_decoding(gains, channel, power, noise, blocklength, rate).failure()


def irc_sic_failure(gains, power, noise, blocklength=200, rate=2.0) -> np.ndarray:
    """Scenario 3 failure probability (..., N); see :func:`irc_sic_decoding`."""
    return irc_sic_decoding(gains, power, noise, blocklength, rate).failure()


def failure_of(scenario: int, gains, allocation, radio) -> np.ndarray:
    """``decode(scenario, gains, allocation, radio).failure()`` (..., N), for an allocation
    valid by construction (a mapping's or a policy's): Scenario 1 in one compiled call, without
    the checks and the :class:`Decoding` (OMA's failure is its step error)."""
    if scenario != 1:
        return decode(scenario, gains, allocation, radio).failure()
    return _oma_eps(gains, allocation.channel, radio.p_max_w / radio.noise_w, radio.blocklength,
                    radio.rate)


def _oma_eps(gains, channel, snr_scale, blocklength, rate) -> np.ndarray:
    """OMA's step errors (..., N): each scheduled sensor alone at SNR ``gains * snr_scale``."""
    n, m = gains.shape[-2:]
    return kernels.oma_eps(kernels.c_array(gains.reshape(-1, n, m)),
                           kernels.c_array(channel.reshape(-1, n), np.int64), float(snr_scale),
                           kernels.bler_args(blocklength, rate)).reshape(channel.shape)


def decode(scenario: int, gains, allocation, radio) -> Decoding:
    """The :class:`Decoding` of ``allocation`` (a :class:`core.mapping.Allocation`).

    ``radio`` is anything with ``p_max_w``, ``noise_w``, ``blocklength`` and ``rate``
    (a :class:`core.spec.Radio`). Scenario 1 ignores ``allocation.power``: OMA sends at p_max.
    """
    args = (radio.blocklength, radio.rate)
    if scenario == 1:
        return oma_decoding(gains, allocation.channel, radio.p_max_w, radio.noise_w, *args)
    if scenario == 2:
        return sic_decoding(gains, allocation.channel, allocation.power, radio.noise_w, *args)
    if scenario == 3:
        return irc_sic_decoding(gains, allocation.power, radio.noise_w, *args)
    raise ValueError(f"scenario: must be 1, 2 or 3, got {scenario!r}")
