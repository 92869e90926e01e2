"""core.env: shapes, seeding, common random numbers, truncation, Gymnasium conformance."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from core.env import (ENV_ID, RemoteEstimationEnv, RemoteEstimationVectorEnv, Simulator,
                      split_observation)
from core.mapping import virtual_dim
from core.policies import make_policy
from core.spec import generate
from core.streams import STREAMS, BlockDraws, stream_seeds


@pytest.fixture(scope="module")
def spec():
    return generate(6, 3, seed=0)


@pytest.mark.parametrize("scenario,mapping", [(1, "proposed"), (2, "proposed"), (2, "naive"),
                                              (3, "proposed")])
def test_shapes_and_truncation(spec, scenario, mapping):
    env = RemoteEstimationVectorEnv(spec, scenario, num_envs=5, mapping=mapping,
                                    episode_length=7, seed=1)
    obs, _ = env.reset()
    assert obs.shape == (5, 6 + 18) and obs.dtype == np.float32
    assert env.single_action_space.shape == (virtual_dim(scenario, 6, 3, mapping),)
    for t in range(1, 15):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert reward.shape == (5,) and (reward < 0).all()
        assert not terminated.any()
        assert truncated.all() == (t % 7 == 0) and truncated.any() == (t % 7 == 0)
        if t % 7 == 0:
            aoi, _ = split_observation(obs, 6, 3)
            assert (aoi == 1).all()  # already reset
            assert info["final_obs"].shape == obs.shape and info["_final_obs"].all()
    aoi, csi = split_observation(obs, 6, 3)
    assert set(np.unique(csi)) <= set(spec.gain_levels_array.astype(np.float32).astype(float))


def test_reward_is_minus_next_slot_cost(spec):
    env = RemoteEstimationVectorEnv(spec, 1, num_envs=3, episode_length=None, seed=2)
    env.reset()
    for _ in range(20):
        obs, reward, *_ , info = env.step(env.action_space.sample())
        aoi, _ = split_observation(obs, 6, 3)
        np.testing.assert_allclose(-reward, env.sim.costs(aoi).sum(-1))
        delivered = info["delivered"]
        assert (aoi[delivered] == 1).all() and (aoi[~delivered] > 1).all()


def run(spec, scenario, policy_name, seed, steps=60):
    env = RemoteEstimationVectorEnv(spec, scenario, num_envs=3, episode_length=25, seed=seed)
    obs, _ = env.reset()
    policy = make_policy(policy_name, spec, scenario)
    levels, costs = [], []
    for t in range(steps):
        aoi, csi = split_observation(obs, 6, 3)
        obs, reward, *_ = env.step_allocation(policy(aoi, csi, t))
        levels.append(env.sim.levels.copy())
        costs.append(reward)
    return np.array(levels), np.array(costs)


def test_determinism_and_common_random_numbers(spec):
    a_levels, a_costs = run(spec, 2, "greedy", seed=3)
    b_levels, b_costs = run(spec, 2, "greedy", seed=3)
    np.testing.assert_array_equal(a_levels, b_levels)
    np.testing.assert_array_equal(a_costs, b_costs)
    c_levels, c_costs = run(spec, 2, "round_robin", seed=3)
    np.testing.assert_array_equal(a_levels, c_levels)  # same channel path, another policy
    assert not np.array_equal(a_costs, c_costs)
    d_levels, _ = run(spec, 2, "greedy", seed=4)
    assert not np.array_equal(a_levels, d_levels)


def test_vector_env_rows_equal_single_envs(spec):
    vec = RemoteEstimationVectorEnv(spec, 3, num_envs=3, episode_length=10)
    vec_obs, _ = vec.reset(seed=10)
    singles = [RemoteEstimationEnv(spec, 3, episode_length=10) for _ in range(3)]
    single_obs = [e.reset(seed=10 + i)[0] for i, e in enumerate(singles)]
    np.testing.assert_array_equal(vec_obs, np.stack(single_obs))
    rng = np.random.default_rng(0)
    for _ in range(12):
        actions = rng.uniform(-1, 1, vec.action_space.shape).astype(np.float32)
        vec_obs, vec_r, _, vec_tr, vec_info = vec.step(actions)
        for i, e in enumerate(singles):
            obs, r, _, tr, _ = e.step(actions[i])
            if tr:
                np.testing.assert_array_equal(vec_info["final_obs"][i], obs)
                obs, _ = e.reset()
            else:
                np.testing.assert_array_equal(vec_obs[i], obs)
            assert vec_r[i] == pytest.approx(r)


def test_gymnasium_checker_and_registration(spec):
    check_env(RemoteEstimationEnv(spec, 2), skip_render_check=True)
    env = gym.make(ENV_ID, spec=spec, scenario=1)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (24,)
    venv = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="vector_entry_point",
                        spec=spec, scenario=3)
    assert venv.reset(seed=0)[0].shape == (2, 24)


def test_streams_are_named_children_of_the_seed_and_blocking_changes_no_number():
    """The CRN contract of core.streams: a stream is the same child of the seed for every
    simulator that names it, and drawing in blocks yields the numbers of one-by-one draws."""
    seeds = stream_seeds(5)
    assert tuple(seeds) == STREAMS
    children = np.random.SeedSequence(5).spawn(len(STREAMS))
    for name, child in zip(STREAMS, children):
        assert seeds[name].spawn_key == child.spawn_key and seeds[name].entropy == 5
    for normal in (False, True):
        draws = BlockDraws([seeds["channel"], seeds["decoding"]], (3, 2), normal, block=4)
        got = np.stack([draws.next() for _ in range(10)], 1)  # (rows, steps, 3, 2)
        views = BlockDraws([seeds["channel"], seeds["decoding"]], (3, 2), normal, block=4)
        np.testing.assert_array_equal(  # a view read at once: the same numbers
            got, np.stack([views.next(copy=False).copy() for _ in range(10)], 1))
        for row, name in enumerate(("channel", "decoding")):
            rng = np.random.default_rng(seeds[name])
            one = rng.standard_normal if normal else rng.random
            np.testing.assert_array_equal(got[row], np.stack([one((3, 2)) for _ in range(10)]))


def test_env_and_client_world_read_the_same_streams(spec):
    """Row i of core.env with seed s and clients.world with seed s + i draw the same channel
    and decoding numbers (the client's test follows whole runs through both)."""
    from clients.world import World

    sim = Simulator(spec, 2, num_envs=2)
    sim.seed(8)
    world = World.from_spec(spec, 2, seed=9)
    for _ in range(40):
        np.testing.assert_array_equal(sim._channel_draws.next()[1],
                                      world._channel.next()[0].ravel())
        np.testing.assert_array_equal(sim._decode_draws.next()[1], world._decoding.next()[0])


def test_registered_env_works_bare_and_with_the_system_as_keywords(spec, tmp_path):
    env = gym.make(ENV_ID)
    assert env.unwrapped.sim.scenario == 3 and env.observation_space.shape == (60,)
    assert env.unwrapped.sim.spec == generate(10, 5, seed=0)
    check_env(env.unwrapped, skip_render_check=True)
    env = gym.make(ENV_ID, scenario=1, sensors=6, channels=3, system_seed=0,
                   channels_preset="transition")
    assert env.unwrapped.sim.spec == generate(6, 3, seed=0, gain_levels="transition")
    spec.save(tmp_path / "s.json")
    for path in (tmp_path / "s.json", str(tmp_path / "s.json")):
        assert gym.make(ENV_ID, spec=path).unwrapped.sim.spec.to_json() == spec.to_json()
    venv = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="vector_entry_point")
    assert venv.reset(seed=0)[0].shape == (2, 60)
    with pytest.raises(ValueError, match="^sensors: give either spec"):
        gym.make(ENV_ID, spec=spec, sensors=6)


def test_the_docs_stable_baselines3_example_runs(tmp_path, monkeypatch):
    """The first python block of the docs' Gymnasium section, as a user would run it (its
    logger's empty folder, which SB3 makes in the temp directory, in the test's own)."""
    import re
    import tempfile
    from pathlib import Path

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))

    page = (Path(__file__).parents[1] / "docs" / "training.md").read_text()
    section = page[page.index("## As a Gymnasium environment"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    assert "PPO(" in code and "learn(" in code
    namespace: dict = {}
    exec(compile(code, "docs/training.md", "exec"), namespace)
    assert namespace["model"].num_timesteps >= 256
    assert namespace["reward"] == pytest.approx(-namespace["info"]["cost"])


#: sha256 (first 16 hex digits) of the observations of 40 random-action steps of 8 envs
#: (episodes of 16, seed 5, actions from default_rng(2)) and the sum of their rewards, as the
#: env before the compiled kernels (commit 7e6e823) and before the fused env step (ce4044b)
#: gave them: observations are AoIs and gain levels, so they hold bit for bit.
GOLDEN = {
    (10, 5, 1): ("cb9694896c1ac628", -31281.551330737115),
    (10, 5, 2): ("2fa4d9683b5fe9b8", -34634.693031579125),
    (10, 5, 3): ("036da30f8f0f2548", -12738.507501795477),
    (50, 25, 1): ("9b305ae3aa3320bf", -215197.3831892365),
    (50, 25, 2): ("bb521d4fe2a4e7eb", -167933.31382094344),
    (50, 25, 3): ("868b1139c059fa31", -66333.78774996936),
}


@pytest.mark.parametrize("n, m, scenario", sorted(GOLDEN))
def test_observations_and_rewards_equal_the_previous_versions(n, m, scenario):
    import hashlib

    env = RemoteEstimationVectorEnv(generate(n, m, seed=0), scenario, 8, episode_length=16,
                                    seed=5)
    obs, _ = env.reset()
    rng = np.random.default_rng(2)
    digest, total = hashlib.sha256(obs.tobytes()), 0.0
    for _ in range(40):
        action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        obs, reward, *_ = env.step(action)
        digest.update(obs.tobytes())
        total += float(reward.sum())
    want_digest, want_total = GOLDEN[n, m, scenario]
    assert digest.hexdigest()[:16] == want_digest
    assert total == pytest.approx(want_total, rel=1e-12)


@pytest.mark.parametrize("scenario, mapping", [(1, "proposed"), (2, "proposed"),
                                               (3, "proposed"), (2, "naive"), (2, "pack")])
def test_the_fused_step_equals_the_step_of_the_mapped_allocation(scenario, mapping):
    """Simulator.step_virtual (compiled mapping, decoding and draws) against step of
    to_allocation (the mapping, core.access.decode, sample_delivery): the same observations,
    rewards and deliveries, bit for bit, clamped and zero action entries included."""
    spec = generate(10, 5, seed=1)
    fused, plain = (RemoteEstimationVectorEnv(spec, scenario, 6, mapping, episode_length=9,
                                              seed=2) for _ in range(2))
    fused.reset()
    plain.reset()
    rng = np.random.default_rng(3)
    for _ in range(20):
        action = rng.uniform(-1.3, 1.3, fused.action_space.shape).astype(np.float32)
        action[0, :4] = 0.0
        action[1, 1::2] = action[1, 0]  # ties
        got = fused.step(action)
        want = plain.step_allocation(plain.sim.to_allocation(action))
        for a, b in [(got[0], want[0]), (got[1], want[1]), (got[3], want[3]),
                     (got[4]["delivered"], want[4]["delivered"])]:
            np.testing.assert_array_equal(a, b)
