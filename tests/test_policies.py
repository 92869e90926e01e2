"""core.policies and core.evaluate: constraints, stability behaviour, lower bounds."""

import numpy as np
import pytest

from core.env import RemoteEstimationVectorEnv, split_observation
from core.evaluate import evaluate_policy
from core.plant import CostTable
from core.policies import BASELINES, lower_bounds, make_policy, rate_relaxation_bound
from core.spec import SystemSpec, generate
from core.stability import stability_report


@pytest.fixture(scope="module")
def spec():
    return generate(6, 3, seed=1)


@pytest.mark.parametrize("scenario", [1, 2, 3])
@pytest.mark.parametrize("name", BASELINES)
def test_allocations_respect_constraints(spec, scenario, name):
    rng = np.random.default_rng(0)
    policy = make_policy(name, spec, scenario)
    aoi = rng.integers(1, 12, (16, 6))
    csi = spec.gain_levels_array[rng.integers(0, 8, (16, 6, 3))]
    alloc = policy(aoi, csi, rng.integers(0, 100, 16))
    p_max = spec.radio.p_max_w
    if scenario == 3:
        assert alloc.channel is None and alloc.power.shape == (16, 6, 3)
        assert (alloc.power.sum(-1) <= p_max * (1 + 1e-12)).all()
        return
    assert alloc.channel.shape == (16, 6) and alloc.power.shape == (16, 6)
    assert ((alloc.power > 0) == (alloc.channel >= 0)).all() and (alloc.power <= p_max).all()
    if scenario == 1:
        for row in alloc.channel:  # OMA: one sensor per channel
            used = row[row >= 0]
            assert len(used) == len(set(used))
        if name != "persistent":
            assert ((alloc.channel >= 0).sum(-1) == 3).all()


def test_round_robin_cycles_and_persistent_targets_oldest(spec):
    rr = make_policy("round_robin", spec, 1)
    aoi, csi = np.ones((1, 6), dtype=int), np.full((1, 6, 3), 1e-3)
    np.testing.assert_array_equal(rr(aoi, csi, 0).channel[0], [0, 1, 2, -1, -1, -1])
    np.testing.assert_array_equal(rr(aoi, csi, 1).channel[0], [-1, -1, -1, 0, 1, 2])
    persistent = make_policy("persistent", spec, 2)
    aoi = np.array([[3, 7, 7, 1, 2, 5]])
    csi = np.full((1, 6, 3), 1e-6)
    csi[0, 1, 2] = 1e-2
    np.testing.assert_array_equal(persistent(aoi, csi).channel[0], [-1, 2, -1, -1, -1, -1])


def test_greedy_oma_is_the_best_assignment(spec):
    # brute force over all injective maps of 3 channels onto 6 sensors
    from itertools import permutations
    from core.bler import block_error_rate
    rng = np.random.default_rng(4)
    greedy = make_policy("greedy", spec, 1)
    costs = CostTable(spec.plant_matrices())
    r = spec.radio
    for _ in range(5):
        aoi = rng.integers(1, 9, (1, 6))
        csi = spec.gain_levels_array[rng.integers(0, 3, (1, 6, 3))]  # low levels: eps matters
        value = (1 - block_error_rate(csi[0] * r.p_max_w / r.noise_w)) * (
            costs(aoi[0] + 1) - costs.table[:, 1])[:, None]
        best = max(sum(value[s, m] for m, s in enumerate(p)) for p in permutations(range(6), 3))
        ch = greedy(aoi, csi).channel[0]
        got = sum(value[s, ch[s]] for s in range(6) if ch[s] >= 0)
        assert got == pytest.approx(best, rel=1e-12)


def test_lower_bounds_hand_worked():
    # N = 2 sensors, M = 1 channel: rates (1/2, 1/2) are feasible, so the bound is at most
    # sum_n (J_n(1) + J_n(2)) / 2, and above the floor because both cannot have rate 1.
    spec = generate(2, 1, seed=0)
    costs = CostTable(spec.plant_matrices())
    bound = rate_relaxation_bound(costs, 1)
    j = costs.table[:, 1:3]
    assert costs.floor() < bound <= j.mean(1).sum() + 1e-12
    b = lower_bounds(spec, 1)
    assert b["floor"] == pytest.approx(j[:, 0].sum())
    assert set(lower_bounds(spec, 3)) == {"floor"}


def test_bounds_hold_and_greedy_beats_round_robin(spec):
    results = {name: evaluate_policy(spec, 1, make_policy(name, spec, 1), slots=3000, seed=0)
               for name in BASELINES}
    bounds = lower_bounds(spec, 1)
    for r in results.values():
        assert r.mean >= bounds["rate_relaxation"] >= bounds["floor"]
        assert r.ci95[0] <= r.mean <= r.ci95[1]
    assert results["greedy"].mean < results["round_robin"].mean


def unstable(spec: SystemSpec) -> SystemSpec:
    """Same plants, but channels so bad that no packet ever decodes reliably."""
    data = spec.model_dump(mode="json")
    data["channel"]["gain_levels"] = [1e-11 * (k + 1) for k in range(8)]
    return SystemSpec.model_validate(data)


@pytest.mark.parametrize("scenario", [1, 2, 3])
def test_unstable_diverges_stable_stays_bounded(spec, scenario):
    bad = unstable(spec)
    assert not stability_report(bad).necessary
    for name in BASELINES:
        env = RemoteEstimationVectorEnv(bad, scenario, 1, episode_length=None, seed=0)
        obs, _ = env.reset()
        policy = make_policy(name, bad, scenario)
        cost = []
        for t in range(200):
            aoi, csi = split_observation(obs, 6, 3)
            obs, _, _, _, info = env.step_allocation(policy(aoi, csi, t))
            cost.append(info["cost"][0])
        assert np.mean(cost[-50:]) > 1e6 * np.mean(cost[:50]), name
    assert stability_report(spec).sufficient
    result = evaluate_policy(spec, scenario, make_policy("persistent", spec, scenario),
                             slots=4000, seed=0)
    # bounded: a finite mean, and batch means that agree (a diverging run has neither)
    assert np.isfinite(result.mean) and result.mean < 100 * lower_bounds(spec, 1)["floor"]
    assert result.ci95[1] - result.ci95[0] < 0.5 * result.mean
