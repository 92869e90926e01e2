"""The random-number streams of a simulation, shared by core.env and the client's world.

Common random numbers: a seed is split into one independent stream per *kind* of randomness
(:data:`STREAMS`), and every simulator draws the same amount from each stream in every slot,
whatever the policy does. Two policies run with the same seed then see the same channel path and
the same decoding luck; because core.env and clients.world take their streams from the same
:func:`stream_seeds`, a policy also sees the same channel path and luck in both.
"""

from __future__ import annotations

import numpy as np

#: The streams of one seed, in ``SeedSequence(seed).spawn`` order: the channel levels at the
#: start, the channel steps (one uniform per chain per slot), the decoding draws (one uniform
#: per sensor per slot), then the client's plant noise, measurement noise and initial errors.
STREAMS = ("start", "channel", "decoding", "process", "measurement", "initial")


def stream_seeds(seed) -> dict[str, np.random.SeedSequence]:
    """One child ``SeedSequence`` per name of :data:`STREAMS` for ``seed`` (int, None for fresh
    entropy, or a SeedSequence)."""
    root = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    return dict(zip(STREAMS, root.spawn(len(STREAMS))))


class BlockDraws:
    """One step's draws of a fixed ``shape`` from each of ``rows`` generators, drawn in blocks.

    A generator's ``random((k, *shape))`` (or ``standard_normal``) yields the same numbers as k
    calls with ``shape``, so blocking changes nothing but the per-step Python overhead.

    Parameters
    ----------
    seeds : sequence of ``rows`` seeds or SeedSequences, one generator each.
    shape : tuple, the draws of one row in one step.
    normal : standard normal draws instead of uniforms in [0, 1).
    block : steps drawn per generator call.
    """

    def __init__(self, seeds, shape: tuple[int, ...], normal: bool = False, block: int = 32):
        self._rngs = [np.random.default_rng(s) for s in seeds]
        self._normal = normal
        self._block = np.empty((len(self._rngs), block, *shape))
        self._next = block

    def next(self, copy: bool = True) -> np.ndarray:
        """(rows, *shape) draws for one step: a C-contiguous copy, or with ``copy=False`` a
        strided view into the block, for a caller that reads it at once (the block is
        refilled in place ``block`` calls later)."""
        if self._next == self._block.shape[1]:
            for rng, out in zip(self._rngs, self._block):  # in place, contiguous per row
                if self._normal:
                    rng.standard_normal(out=out)
                else:
                    rng.random(out=out)
            self._next = 0
        self._next += 1
        draws = self._block[:, self._next - 1]
        return np.ascontiguousarray(draws) if copy else draws
