"""Short-packet block error rate (the paper's eq. for eps, Polyanskiy's normal approximation).

.. math::

    \\varepsilon(\\gamma) = Q\\left(\\frac{\\log_2(1+\\gamma) - b/l}{\\sqrt{V(\\gamma)/l}}\\right),
    \\qquad V(\\gamma) = \\left(1 - (1+\\gamma)^{-2}\\right)(\\log_2 e)^2,

with :math:`\\varepsilon(0) = 1` (nothing sent, nothing decoded).
"""

from __future__ import annotations

import numpy as np
from scipy.special import ndtr

LOG2E = np.log2(np.e)


def block_error_rate(snr, blocklength: int = 200, rate: float = 2.0) -> np.ndarray:
    """Decoding failure probability of one packet, elementwise.

    Parameters
    ----------
    snr : array_like
        Linear SNR or SINR (not dB), any shape, ``>= 0``.
    blocklength : int
        Packet length l in channel uses (symbols).
    rate : float
        Code rate b/l in bits per channel use.

    Returns
    -------
    numpy.ndarray
        eps in [0, 1], same shape as ``snr``; exactly 1 where ``snr == 0``.
        Finite and warning-free for every snr >= 0, tiny and huge included.
    """
    snr = np.asarray(snr, dtype=np.float64)
    # log1p / expm1 keep C and V accurate for tiny snr, where 1 + snr rounds to 1.
    log1p = np.log1p(snr)
    capacity = log1p * LOG2E
    dispersion = -np.expm1(-2.0 * log1p) * LOG2E**2
    positive = snr > 0
    # sqrt before dividing: V is subnormal for snr ~ 1e-320 and l / V would overflow.
    x = (capacity - rate) * np.sqrt(blocklength) / np.sqrt(np.where(positive, dispersion, 1.0))
    return np.where(positive, ndtr(-x), 1.0)
