"""Average sum MSE of a policy over a long run, with a confidence interval.

Every policy evaluated with the same ``seed`` sees the same channel paths and decoding draws
(common random numbers, see :mod:`core.env`), so differences between policies are not luck.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.special import stdtrit  # Student-t quantile, without scipy.stats' import time

from core.env import RemoteEstimationVectorEnv, split_observation

#: Consecutive blocks of a run whose means the confidence interval is taken over.
CI_BATCHES = 20


PROGRESS_EVERY = 100  # slots between two calls of evaluate_policy's progress callback


def batch_means_half_width(x, batches: int = CI_BATCHES) -> float:
    """Half width of a 95 % Student-t interval for the mean of ``x``, over batch means.

    Parameters
    ----------
    x : (T, ...) array
        Per-slot values; axis 0 is time, any further axes are independent runs.
    batches : int
        Axis 0 is cut into this many consecutive blocks (at most T // 2, at least 2; the last
        T % batches slots are left out), and the block means of every run are the samples:
        blocks long against the correlation time make them nearly independent.

    Returns
    -------
    float, ``inf`` where the interval is not finite (a diverging run, or too few samples).
    """
    x = np.asarray(x, dtype=np.float64)
    slots = x.shape[0]
    batches = max(2, min(batches, slots // 2))
    usable = slots - slots % batches
    with np.errstate(invalid="ignore", over="ignore"):
        means = x[:usable].reshape(batches, -1, *x.shape[1:]).mean(1).ravel()
        half = float(stdtrit(means.size - 1, 0.975) * means.std(ddof=1) / np.sqrt(means.size))
    return half if np.isfinite(half) else float("inf")


@dataclass(frozen=True)
class EvalResult:
    """Average sum MSE over ``slots`` slots in each of ``num_envs`` independent runs.

    ``ci95`` is a 95 % Student-t interval over batch means (``batches`` consecutive blocks
    of every run), which absorbs the correlation between nearby slots.
    """

    mean: float
    ci95: tuple[float, float]
    slots: int
    num_envs: int
    seed: int
    per_env: tuple[float, ...]

    def to_dict(self) -> dict:
        return asdict(self)


def evaluate_policy(spec, scenario: int, policy, slots: int = 10_000, seed: int = 0,
                    num_envs: int = 1, mapping: str = "proposed",
                    batches: int = CI_BATCHES, progress=None) -> EvalResult:
    """Run ``policy(aoi, csi, slot) -> Allocation`` for ``slots`` slots; average the sum cost.

    The cost of step t is the sum MSE of slot t + 1, the first slot the decision changes.
    ``progress``: called with the number of slots just done, every :data:`PROGRESS_EVERY`
    slots and at the end (e.g. a progress bar's ``update``).
    """
    env = RemoteEstimationVectorEnv(spec, scenario, num_envs, mapping, episode_length=None)
    obs, _ = env.reset(seed=seed)
    n, m = spec.n_sensors, spec.n_channels
    cost = np.empty((slots, num_envs))
    reported = 0
    for t in range(slots):
        aoi, csi = split_observation(obs, n, m)
        obs, _, _, _, info = env.step_allocation(policy(aoi, csi, t))
        cost[t] = info["cost"]
        if progress is not None and ((t + 1) % PROGRESS_EVERY == 0 or t + 1 == slots):
            progress(t + 1 - reported)
            reported = t + 1
    mean = float(cost.mean())
    half = batch_means_half_width(cost, batches)
    return EvalResult(mean, (mean - half, mean + half), slots, num_envs, seed,
                      tuple(float(x) for x in cost.mean(0)))
