"""Average sum MSE of a policy over a long run, with a confidence interval.

Every policy evaluated with the same ``seed`` sees the same channel paths and decoding draws
(common random numbers, see :mod:`core.env`), so differences between policies are not luck.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import stats

from core.env import RemoteEstimationVectorEnv, split_observation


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
                    num_envs: int = 1, mapping: str = "proposed", batches: int = 20) -> EvalResult:
    """Run ``policy(aoi, csi, slot) -> Allocation`` for ``slots`` slots; average the sum cost.

    The cost of step t is the sum MSE of slot t + 1, the first slot the decision changes.
    """
    env = RemoteEstimationVectorEnv(spec, scenario, num_envs, mapping, episode_length=None)
    obs, _ = env.reset(seed=seed)
    n, m = spec.n_sensors, spec.n_channels
    cost = np.empty((slots, num_envs))
    for t in range(slots):
        aoi, csi = split_observation(obs, n, m)
        obs, _, _, _, info = env.step_allocation(policy(aoi, csi, t))
        cost[t] = info["cost"]
    batches = max(2, min(batches, slots // 2))
    usable = slots - slots % batches
    block_means = cost[:usable].reshape(batches, -1, num_envs).mean(1).ravel()
    mean = float(cost.mean())
    half = float(stats.t.ppf(0.975, block_means.size - 1) * stats.sem(block_means))
    if not np.isfinite(half):
        half = float("inf")
    return EvalResult(mean, (mean - half, mean + half), slots, num_envs, seed,
                      tuple(float(x) for x in cost.mean(0)))
