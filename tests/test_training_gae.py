"""GAE against hand-computed cases, including the bootstrap at a truncation (never zeroed)."""

import pytest

torch = pytest.importorskip("torch")

from training.common import transform_reward  # noqa: E402
from training.ppo import gae  # noqa: E402


def t(x):
    return torch.tensor(x, dtype=torch.float32)


def test_gae_hand_computed_with_bootstrap_at_truncation():
    # One env, T = 3, truncated after the last step: V(s_3) = 2.0 is the pre-reset final obs.
    rewards = t([[1.0], [2.0], [3.0]])
    values = t([[0.5], [1.0], [1.5]])
    next_values = t([[1.0], [1.5], [2.0]])
    cuts = torch.tensor([[False], [False], [True]])
    gamma, lam = 0.9, 0.8
    # delta_2 = 3 + 0.9*2.0 - 1.5 = 3.3 (bootstraps from V(final_obs), not 0)
    # delta_1 = 2 + 0.9*1.5 - 1.0 = 2.35;  A_1 = 2.35 + 0.72*3.3 = 4.726
    # delta_0 = 1 + 0.9*1.0 - 0.5 = 1.4;   A_0 = 1.4 + 0.72*4.726 = 4.80272
    adv = gae(rewards, values, next_values, cuts, gamma, lam)
    assert adv[:, 0].tolist() == pytest.approx([4.80272, 4.726, 3.3], abs=1e-5)


def test_gae_cut_in_the_middle_stops_the_recursion_but_bootstraps():
    # Two envs, T = 4. Env 0 is cut after step 1: steps 2, 3 belong to the next episode.
    rewards = t([[1.0, 1.0], [1.0, 1.0], [1.0, 1.0], [1.0, 1.0]])
    values = t([[0.0, 0.0], [0.0, 0.0], [5.0, 0.0], [0.0, 0.0]])
    next_values = t([[0.0, 0.0], [10.0, 5.0], [0.0, 0.0], [0.0, 0.0]])  # V(final obs) = 10
    cuts = torch.tensor([[False, False], [True, False], [False, False], [False, False]])
    g, lam = 0.5, 1.0
    adv = gae(rewards, values, next_values, cuts, g, lam)
    # env 0: A_3 = 1; A_2 = 1 - 5 + 0.5*1 = -3.5; A_1 = 1 + 0.5*10 = 6 (no recursion into
    # the next episode); A_0 = 1 + 0.5*6 = 4
    assert adv[:, 0].tolist() == pytest.approx([4.0, 6.0, -3.5, 1.0])
    # env 1 (no cut): A_3 = 1, A_2 = 1.5, A_1 = 1 + 0.5*5 + 0.5*1.5 = 4.25, A_0 = 1 + 0.5*4.25
    assert adv[:, 1].tolist() == pytest.approx([3.125, 4.25, 1.5, 1.0])


def test_gae_infinite_horizon_exact_value_gives_zero_advantage():
    # Constant reward r forever: V = r / (1 - gamma) everywhere. With the truncation
    # bootstrapped from V(s_T) every advantage is 0; zeroing it would make A_{T-1} = -gamma V.
    r, g = -2.0, 0.95
    v = r / (1 - g)
    T = 6
    rewards = torch.full((T, 1), r)
    values = torch.full((T, 1), v)
    cuts = torch.zeros((T, 1), dtype=torch.bool)
    cuts[-1] = True
    adv = gae(rewards, values, values.clone(), cuts, g, 0.95)
    assert adv.abs().max().item() == pytest.approx(0.0, abs=1e-4)


def test_reward_transforms():
    import numpy as np
    cost = np.array([40.0, 80.0])
    assert transform_reward(cost, "none", 40.0).tolist() == [-40.0, -80.0]
    assert transform_reward(cost, "floor", 40.0).tolist() == [-1.0, -2.0]
    assert transform_reward(cost, "log", 40.0).tolist() == pytest.approx([0.0, -np.log(2)])
