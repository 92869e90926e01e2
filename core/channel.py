"""Markov block-fading channels: one H-state chain per (sensor, channel) pair (DESIGN)."""

from __future__ import annotations

import numpy as np


class MarkovChannels:
    """Independent H-state Markov chains, one per (sensor, channel) pair.

    Parameters
    ----------
    transitions : (N, M, H, H) row-stochastic array
        ``transitions[n, m, i, j] = Pr[level j at t+1 | level i at t]``.
    gain_levels : (H,) power gains, increasing.
    """

    def __init__(self, transitions, gain_levels):
        self.transitions = np.asarray(transitions, dtype=np.float64)
        self.gain_levels = np.asarray(gain_levels, dtype=np.float64)
        n, m, h, _ = self.transitions.shape
        self.shape = (n, m)
        self.n_levels = h
        # Flattened cumulative rows: row (n*M + m)*H + i is the CDF of the next level.
        cdf = np.cumsum(self.transitions, axis=-1).reshape(n * m * h, h)
        cdf[:, -1] = np.inf  # rounding can never push a draw past the last level
        self._cdf = cdf
        self._row0 = (np.arange(n * m) * h).reshape(n, m)

    def initial(self, uniforms) -> np.ndarray:
        """Levels (..., N, M) drawn uniformly at random from ``uniforms`` in [0, 1)."""
        return np.minimum((np.asarray(uniforms) * self.n_levels).astype(np.int64), self.n_levels - 1)

    def step(self, levels: np.ndarray, uniforms: np.ndarray) -> np.ndarray:
        """Next levels (..., N, M) by inverse CDF: ``uniforms`` (..., N, M) in [0, 1)."""
        rows = self._cdf[self._row0 + levels]  # (..., N, M, H)
        return (rows <= uniforms[..., None]).sum(-1)

    def gains(self, levels: np.ndarray) -> np.ndarray:
        """Power gains (..., N, M) of the levels."""
        return self.gain_levels[levels]
