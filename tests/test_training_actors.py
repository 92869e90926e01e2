"""training.actors: the in-graph system features against core (numpy), and the layouts."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from core.bler import block_error_rate  # noqa: E402
from core.mapping import MAPPING_SCENARIOS, MAPPINGS, PRIORITY_SCALE, virtual_dim  # noqa: E402
from core.plant import CostTable  # noqa: E402
from core.spec import generate  # noqa: E402
from training.actors import TAU_CAP, PairActor, PairCritic, SystemFeatures  # noqa: E402


@pytest.fixture(scope="module")
def spec():
    return generate(5, 3, seed=4)


def test_features_equal_core(spec):
    rng = np.random.default_rng(0)
    aoi = rng.integers(0, 2 * TAU_CAP, (16, 5))
    csi = 10.0 ** rng.uniform(-9, 0, (16, 5, 3))  # any positive gain, levels or not
    pair, sensor = SystemFeatures(spec)(torch.tensor(aoi, dtype=torch.float32),
                                        torch.tensor(csi, dtype=torch.float32))
    r = spec.radio
    ok = 1 - block_error_rate(csi.astype(np.float32).astype(np.float64) * r.p_max_w / r.noise_w,
                              r.blocklength, r.rate)
    np.testing.assert_allclose(pair[..., 2].numpy(), ok, atol=2e-6)
    # the log is accurate far into the tail, where 1 - eps itself underflows float32
    log_ok = np.log(np.maximum(ok, 1e-30))
    assert np.abs(pair[..., 3].numpy() * 10 - log_ok)[ok > 1e-25].max() < 2e-2
    costs = CostTable(spec.plant_matrices())
    tau = np.clip(aoi, 1, TAU_CAP)
    log_u = np.log(costs(tau + 1) - costs.table[:, 1])
    np.testing.assert_allclose(sensor[..., 0].numpy() * 10, log_u - log_u.mean(-1, keepdims=True),
                               atol=2e-4)


def test_next_slot_features_are_the_pairs_law_one_slot_on():
    """With ``next_slot``: a gain at level i of its pair reads next_ok[n, m, i] (a gain between
    levels: the nearest in log10), and each sensor reads log u(tau + 1) - log u(tau); the
    first features are those without."""
    spec = generate(4, 2, seed=1, gain_levels="transition")
    rng = np.random.default_rng(3)
    levels = spec.gain_levels_array
    index = rng.integers(0, levels.size, (8, 4, 2))
    jitter = 10.0 ** rng.uniform(-0.02, 0.02, index.shape)  # well within half a level step
    aoi = rng.integers(0, TAU_CAP + 3, (8, 4))
    aoi[0], aoi[1] = [0, 1, TAU_CAP - 1, TAU_CAP], [2, 3, 5, 8]
    aoi = torch.tensor(aoi, dtype=torch.float32)
    csi = torch.tensor(levels[index] * jitter, dtype=torch.float32)
    pair, sensor = SystemFeatures(spec, next_slot=True)(aoi, csi)
    plain_pair, plain_sensor = SystemFeatures(spec)(aoi, csi)
    assert pair.shape[-1] == 7 and sensor.shape[-1] == 3
    torch.testing.assert_close(pair[..., :5], plain_pair)
    torch.testing.assert_close(sensor[..., :2], plain_sensor)
    r = spec.radio
    ok = 1 - block_error_rate(levels * r.p_max_w / r.noise_w, r.blocklength, r.rate)
    want = np.einsum("nmij,j->nmi", spec.transitions_array, ok)
    n, m = np.meshgrid(np.arange(4), np.arange(2), indexing="ij")
    np.testing.assert_allclose(pair[..., 5].numpy(), want[n, m, index], rtol=1e-6)
    costs = CostTable(spec.plant_matrices())

    def log_u(a):  # AoI 0 reads as 1, above TAU_CAP as TAU_CAP
        return np.log(costs(np.clip(a, 1, TAU_CAP) + 1) - costs.table[:, 1])

    a = aoi.numpy().astype(int)
    np.testing.assert_allclose(sensor[..., 2].numpy() * 10, log_u(a + 1) - log_u(a), atol=2e-4)


@pytest.mark.parametrize("scenario,mapping", [(s, mp) for mp in MAPPINGS if mp != "value"
                                              for s in MAPPING_SCENARIOS[mp]])
def test_pair_actor_layout_and_critic(spec, scenario, mapping):
    actor = PairActor(spec, scenario, mapping, hidden=8)
    aoi, csi = torch.ones(7, 5), torch.full((7, 5, 3), 1e-4)
    mean, std = actor(aoi, csi)
    d = virtual_dim(scenario, 5, 3, mapping)
    assert mean.shape == std.shape == (7, d) and (std > 0).all() and (mean.abs() <= 1).all()
    assert PairCritic(spec, hidden=8)(aoi, csi).shape == (7,)


def test_pack_actor_starts_at_the_greedy_order(spec):
    """Untrained, the pack actor's priorities are the state's relative log urgencies / 100."""
    actor = PairActor(spec, 2, "pack", hidden=8)
    aoi = torch.tensor([[1.0, 4, 2, 9, 3]])
    with torch.no_grad():
        pri = actor.mean(aoi, torch.full((1, 5, 3), 1e-4)).reshape(5, 5)[:, 0].numpy()
    costs = CostTable(spec.plant_matrices())
    log_u = np.log(costs(aoi.numpy().astype(int) + 1) - costs.table[:, 1])[0]
    np.testing.assert_allclose(pri, (log_u - log_u.mean()) / PRIORITY_SCALE, atol=1e-6)


def _assignment_value_ratio(actor, spec) -> float:
    """Expected cost reduction of ``actor``'s assign allocations over the greedy's, summed over
    20 slots of 16 envs driven by the greedy (equal-value assignments differ in channels, so
    values are compared)."""
    from core.access import decode
    from core.env import RemoteEstimationVectorEnv, split_observation
    from core.mapping import to_allocation
    from core.policies import make_policy
    n, m = spec.n_sensors, spec.n_channels
    env = RemoteEstimationVectorEnv(spec, 1, num_envs=16, mapping="assign")
    obs, _ = env.reset(seed=99)
    greedy, got_value, want_value = make_policy("greedy", spec, 1), [], []
    for _ in range(20):
        aoi, csi = split_observation(obs, n, m)
        with torch.no_grad():
            a = actor.mean(torch.tensor(aoi, dtype=torch.float32),
                           torch.tensor(csi, dtype=torch.float32)).numpy()
        want = greedy(aoi, csi)
        got = to_allocation(1, a, n, m, spec.radio.p_max_w, "assign")
        for alloc, out in ((got, got_value), (want, want_value)):
            ok = 1 - decode(1, csi, alloc, spec.radio).failure()
            out.append((ok * greedy.urgency(aoi)).sum(-1))
        obs, *_ = env.step_allocation(want)
    return float(np.sum(got_value) / np.sum(want_value))


@pytest.mark.parametrize("family", ["paper", "transition"])
def test_assign_actor_starts_at_the_greedy_assignment(family):
    """Untrained, the assign actor's scores are the greedy's relative values: its assignment
    delivers exactly what the greedy's does, on any system (no cloning)."""
    spec = generate(7, 3, seed=2, gain_levels=family)
    ratio = _assignment_value_ratio(PairActor(spec, 1, "assign", hidden=8), spec)
    assert abs(ratio - 1) <= 1e-6


def test_cloning_keeps_the_greedy_assignment():
    """DAgger towards the greedy's +-1 pair targets (a few seconds) keeps the assign actor's
    allocation as good as the greedy's on states it never saw."""
    from training.expert import clone
    from training.ppo import PPOConfig, make_actor
    spec = generate(5, 2, seed=1)
    cfg = PPOConfig.build(scenario=1, n_sensors=5, n_channels=2, mapping="assign", actor="pairs",
                          expert="greedy", pair_hidden=32, bc_rounds=2, bc_envs=8, bc_steps=32,
                          bc_grad_steps=300).finalize()
    torch.manual_seed(0)
    actor = make_actor(cfg, spec)
    stats = clone(actor, [spec], cfg, seed=0)
    assert stats["rounds"] == 2 and stats["states"] == 2 * 8 * 32
    assert 0.98 <= _assignment_value_ratio(actor, spec) <= 1 + 1e-9  # never beats the best
