"""Markov block-fading channels: one H-state chain per (sensor, channel) pair (DESIGN)."""

from __future__ import annotations

import numpy as np

from core import kernels


def alias_tables(probabilities: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Walker/Vose alias tables for each row of ``probabilities`` (R, H), rows summing to 1.

    Returns ``(keep, alias)``, both (R, H): a draw picks column k uniformly, keeps it with
    probability ``keep[r, k]`` and otherwise takes ``alias[r, k]``. Exact, O(1) per draw.
    """
    rows, h = probabilities.shape
    keep = np.ones((rows, h))
    alias = np.tile(np.arange(h), (rows, 1))
    for r in range(rows):
        scaled = probabilities[r] * h
        small = [k for k in range(h) if scaled[k] < 1.0]
        large = [k for k in range(h) if scaled[k] >= 1.0]
        while small and large:
            s, g = small.pop(), large.pop()
            keep[r, s], alias[r, s] = scaled[s], g
            scaled[g] -= 1.0 - scaled[s]
            (small if scaled[g] < 1.0 else large).append(g)
        # leftovers are 1 up to rounding: keep them
    return keep, alias


def step_tables(probabilities: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The alias tables of ``probabilities`` (R, H) as :func:`core.kernels.markov_step` reads
    them: per entry (row, column), flat, the fraction ``fraction`` (R H,) in [0, 1) below
    which a draw keeps the column, and the two outcomes ``outcomes`` (R H, 2) int64: [alias,
    column].

    The fraction and alias are those of one float per entry, ``alias + keep`` (keep < 1; the
    column itself where keep is 1), as the step read them before: the same draws give the
    same levels. The step then picks an outcome by index, not by a branch, which a random
    draw mispredicts half the time.
    """
    keep, alias = alias_tables(probabilities)
    columns = np.broadcast_to(np.arange(probabilities.shape[1]), keep.shape)
    entry = np.where(keep >= 1.0, columns, alias) + np.where(keep >= 1.0, 0.0, keep)
    alias = entry.astype(np.int64)  # floor: entries are >= 0
    return (entry - alias).ravel(), np.stack([alias.ravel(), columns.ravel()], axis=1)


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
        # a writeable copy: the kernel's compiled type (a read-only view, e.g. a spec's array,
        # would be a type of its own, compiled at the first step instead of by kernels.warm)
        self.gain_levels = np.array(gain_levels, dtype=np.float64)
        n, m, h, _ = self.transitions.shape
        self.shape = (n, m)
        self.n_levels = h
        self._fraction, outcomes = step_tables(self.transitions.reshape(n * m * h, h))
        self._outcomes = outcomes.ravel()  # 2 per entry, as the kernel reads them
        # flat index of row (n, m, level = 0) per chain n M + m, in units of table entries
        self._flat_base = np.arange(n * m) * h * h

    def initial(self, uniforms) -> np.ndarray:
        """Levels (..., N, M) drawn uniformly at random from ``uniforms`` in [0, 1)."""
        return np.minimum((np.asarray(uniforms) * self.n_levels).astype(np.int64), self.n_levels - 1)

    def step(self, levels: np.ndarray, uniforms: np.ndarray) -> np.ndarray:
        """Next levels (..., N, M), one uniform in [0, 1) per chain (alias method).

        The integer part of ``H u`` picks the column and its fractional part, uniform and
        independent of it, decides between the column and its alias.
        """
        shape = np.broadcast_shapes(np.shape(levels), np.shape(uniforms))
        chains = self._flat_base.size
        levels = kernels.c_array(np.broadcast_to(levels, shape).reshape(-1, chains), np.int64)
        uniforms = kernels.c_array(np.broadcast_to(uniforms, shape).reshape(-1, chains))
        out = np.empty_like(levels)
        self._advance(levels, uniforms, out, np.empty(levels.shape))
        return out.reshape(shape)

    def advance(self, levels: np.ndarray, uniforms: np.ndarray, gains: np.ndarray,
                out: np.ndarray | None = None) -> None:
        """:meth:`step` into a simulator's own arrays: the next levels of ``levels`` (B, N, M)
        int64 C-contiguous into ``out`` (the same; default: ``levels`` itself, in place) and
        their power gains into ``gains`` (B, N, M) float64 C-contiguous; ``uniforms``
        (B, N M) or (B, N, M) float64, any strides."""
        b = levels.shape[0]
        out = levels if out is None else out
        self._advance(levels.reshape(b, -1), uniforms.reshape(b, -1), out.reshape(b, -1),
                      gains.reshape(b, -1))

    def _advance(self, levels, uniforms, out, gains) -> None:
        kernels.markov_step(levels, uniforms, self._fraction, self._outcomes, self._flat_base,
                            self.n_levels, self.gain_levels, out, gains)

    def gains(self, levels: np.ndarray) -> np.ndarray:
        """Power gains (..., N, M) of the levels."""
        return self.gain_levels[levels]
