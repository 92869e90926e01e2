"""Wiring, not functions: what the learners store from the environment at an episode's cut.

Every episode ends in a truncation; the successor of its last step is the pre-reset
observation ``info["final_obs"]`` (the vector env returns the next episode's first observation
instead). PPO's rollout must bootstrap from it and DQN's replay must store it as ``next``: with
either line removed, the learners would silently bootstrap across episodes.
"""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from core.spec import generate  # noqa: E402
from training import dqn, ppo  # noqa: E402
from training.runner import Run  # noqa: E402

T, E = 6, 3


@pytest.fixture(scope="module")
def spec():
    return generate(3, 2, seed=1)


def _spy(envs, method: str) -> list:
    """Record what ``envs.<method>`` returns: (next obs, truncated, final_obs or None)."""
    seen, real = [], getattr(envs, method)

    def step(*args, **kwargs):
        out = real(*args, **kwargs)
        obs, _, _, trunc, info = out
        final = info["final_obs"].copy() if trunc.any() else None
        seen.append((obs.copy(), trunc.copy(), final))
        return out
    setattr(envs, method, step)
    return seen


def _expected_successors(seen) -> np.ndarray:
    """(T, E, obs) the true s_{t+1}: the pre-reset observation at a cut, else the next obs."""
    out = []
    for obs, trunc, final in seen:
        row = obs.copy()
        if final is not None:
            row[trunc] = final[trunc]
        out.append(row)
    return np.stack(out)


def _check_cuts_differ(seen) -> None:
    """The test can fail: at a cut the reset observation is not the pre-reset one."""
    obs, trunc, final = seen[-1]
    assert trunc.all() and not np.allclose(obs[trunc], final[trunc])


def test_ppo_rollout_bootstraps_from_the_pre_reset_observation(spec, tmp_path):
    cfg = ppo.PPOConfig.build(scenario=2, n_sensors=3, n_channels=2, seed=0, episodes=E,
                              num_envs=E, episode_length=T, eval_slots=10, eval_envs=1)
    algo = ppo.PPO(cfg, spec, Run(tmp_path / "ppo", "ppo", cfg, spec, resume=False))
    seen = _spy(algo.envs, "step")
    buf = algo.rollout(0)
    _check_cuts_differ(seen)
    np.testing.assert_allclose(buf["boot"].numpy(), _expected_successors(seen), rtol=1e-6)
    np.testing.assert_array_equal(buf["cut"].numpy(), np.stack([t for _, t, _ in seen]))


def test_dqn_replay_stores_the_pre_reset_observation_as_next(spec, tmp_path):
    cfg = dqn.DQNConfig.build(n_sensors=3, n_channels=2, seed=0, episodes=E, num_envs=E,
                              episode_length=T, learning_starts=10**6, minibatch_size=4,
                              buffer_per_nm=100)
    algo = dqn.DQN(cfg, spec, Run(tmp_path / "dqn", "dqn", cfg, spec, resume=False))
    seen = _spy(algo.envs, "step_allocation")
    algo.update(0)
    _check_cuts_differ(seen)
    stored = algo.buffer["next"][: T * E].reshape(T, E, -1)
    np.testing.assert_allclose(stored, _expected_successors(seen), rtol=1e-6)
