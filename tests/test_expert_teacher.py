"""The lookahead teacher as an expert (training.expert, expert iteration) and the small
systems' exact optimum on the cards (core.optimal.card_optimum, core.artifact.Optimum)."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from core.artifact import Card, Optimum  # noqa: E402
from core.features import CONSTANTS, feature_constants  # noqa: E402
from core.mapping import to_allocation  # noqa: E402
from core.optimal import CappedMDP, card_optimum  # noqa: E402
from core.policies import make_policy, virtual_action_policy  # noqa: E402
from core.spec import generate  # noqa: E402
from core.teacher import Teacher  # noqa: E402
from training.common import set_torch_threads  # noqa: E402
from training.expert import EXPERTS, clone, expert_targets, loss_weights, make_expert  # noqa: E402
from training.ppo import PPOConfig, make_actor  # noqa: E402


def _cfg(n, m, **kw):
    fields = dict(scenario=2, n_sensors=n, n_channels=m, mapping="pack", actor="pairs",
                  expert="teacher", teacher_rollout_slots=0)
    return PPOConfig.build(**(fields | kw)).finalize()


def test_the_teacher_is_an_expert_by_name():
    spec = generate(3, 1, seed=0, gain_levels="transition")
    assert "teacher" in EXPERTS
    expert = make_expert(_cfg(3, 1, teacher_rollout_slots=1, teacher_rollouts=4,
                              teacher_keep=3), spec)
    assert isinstance(expert, Teacher)
    assert (expert.rollout_slots, expert.rollouts, expert.keep) == (1, 4, 3)
    assert make_expert(_cfg(3, 1, expert="greedy"), spec).__class__.__name__ != "Teacher"
    with pytest.raises(ValueError, match="teacher"):
        PPOConfig.build(scenario=1, n_sensors=3, n_channels=1, expert="teacher").finalize()
    with pytest.raises(ValueError, match="expert"):
        PPOConfig.build(scenario=2, n_sensors=3, n_channels=1, expert="oracle").finalize()


def test_the_optimum_is_the_expert_where_it_can_be_solved_and_the_teacher_elsewhere():
    """expert "optimum": core.optimal's action table on a (2,1) system (its plans are the
    optimum's, its solve the one core.optimal gives), the teacher past ``optimum_states``; a
    DAgger round clones it; one expert per system may be given to clone instead."""
    small = generate(2, 1, seed=0, gain_levels="transition")
    cfg = _cfg(2, 1, expert="optimum", optimum_aoi_cap=8, pair_hidden=8, bc_rounds=2,
               bc_envs=2, bc_steps=8, bc_grad_steps=5)
    expert = make_expert(cfg, small)
    assert "optimum" in EXPERTS and not isinstance(expert, Teacher)
    mdp = CappedMDP(small, 2, 8)
    solution = mdp.solve()
    assert expert.cost == pytest.approx(solution.cost, rel=1e-9)
    rng = np.random.default_rng(0)
    aoi = rng.integers(1, 12, (64, 2))  # above the cap too: read as the cap
    csi = small.gain_levels_array[rng.integers(0, small.n_levels, (64, 2, 1))]
    want = mdp.table_policy(solution.policy)(aoi, csi)
    got = expert(aoi, csi)
    np.testing.assert_array_equal(got.channel, want.channel)
    np.testing.assert_array_equal(got.power, want.power)
    np.testing.assert_array_equal(expert.urgency(aoi), make_policy("greedy", small, 2).urgency(aoi))
    assert isinstance(make_expert(_cfg(3, 1, expert="optimum", optimum_states=10), small), Teacher)
    set_torch_threads(1)
    stats = clone(make_actor(cfg, small), [small], cfg, seed=0)
    assert stats["states"] == 2 * 2 * 8 and np.isfinite(stats["loss"])
    with pytest.raises(ValueError, match="one per system"):
        clone(make_actor(cfg, small), [small], cfg, seed=0, experts=[expert, expert])
    with pytest.raises(ValueError, match="scenarios 2 and 3"):
        PPOConfig.build(scenario=1, n_sensors=3, n_channels=1, expert="optimum").finalize()


@pytest.mark.parametrize("n,m", [(3, 1), (6, 3)])
def test_the_teachers_targets_map_back_to_its_allocations(n, m):
    """The pack mapping's inverse explains the teacher's plans (most of them reorderings or
    one sensor's mask): each target maps back to the teacher's allocation."""
    spec = generate(n, m, seed=1, gain_levels="transition")
    teacher = make_expert(_cfg(n, m), spec)
    rng = np.random.default_rng(0)
    aoi = rng.integers(1, 12, (256, n))
    csi = spec.gain_levels_array[rng.integers(0, spec.n_levels, (256, n, m))]
    allocation = teacher(aoi, csi)
    greedy = make_policy("greedy", spec, 2)(aoi, csi)
    assert not ((greedy.channel == allocation.channel).all(-1)
                & np.isclose(greedy.power, allocation.power).all(-1)).all()  # not the greedy
    target = expert_targets(teacher, 2, "pack", spec, aoi, csi, allocation)
    back = to_allocation(2, target, n, m, spec.radio.p_max_w, "pack", csi=csi, radio=spec.radio)
    np.testing.assert_array_equal(back.channel, allocation.channel)
    np.testing.assert_allclose(back.power, allocation.power)


def test_the_cloning_loss_weighs_priorities_and_power_caps_per_sensor():
    """pack's virtual action is [priority, power cap, M channel scores] per sensor."""
    w = loss_weights(_cfg(3, 2, bc_priority_weight=100.0, bc_power_weight=20.0), 3, 2)
    np.testing.assert_array_equal(w.numpy(), np.tile([100.0, 20.0, 1.0, 1.0], 3))
    assert loss_weights(_cfg(3, 2, mapping="assign", scenario=1, expert="greedy"),
                        3, 2).shape == ()


def test_a_short_dagger_round_from_the_teacher_runs():
    spec = generate(4, 2, seed=0, gain_levels="transition")
    cfg = _cfg(4, 2, pair_hidden=16, bc_rounds=2, bc_envs=4, bc_steps=16, bc_grad_steps=20,
               bc_priority_weight=100.0)
    set_torch_threads(1)
    torch.manual_seed(0)
    records = []
    stats = clone(make_actor(cfg, spec), [spec], cfg, seed=0, log=records.append)
    assert stats["rounds"] == 2 and stats["states"] == 2 * 4 * 16
    assert np.isfinite(stats["loss"]) and len(records) == 2


def test_the_cloning_rate_decays_linearly_to_its_last_value():
    spec = generate(3, 1, seed=0, gain_levels="transition")
    set_torch_threads(1)
    rates = {}
    for end in (1.0, 0.1):
        cfg = _cfg(3, 1, pair_hidden=8, bc_rounds=2, bc_envs=2, bc_steps=4, bc_grad_steps=5,
                   bc_lr=1e-3, bc_lr_end=end)
        records = []
        clone(make_actor(cfg, spec), [spec], cfg, seed=0, log=records.append)
        rates[end] = [r["bc_lr"] for r in records]
    assert rates[1.0] == [1e-3, 1e-3]  # constant, bit for bit: the recipes of before
    # 10 steps, 9 decays of 0.9e-3 / 9: after round 1's 5 steps 1e-3 - 5e-4, the last at 1e-4
    np.testing.assert_allclose(rates[0.1], [5e-4, 1e-4], rtol=1e-9)
    with pytest.raises(ValueError, match="bc_lr_end"):
        _cfg(3, 1, bc_lr_end=1.5)


def test_next_slot_features_only_for_the_pair_networks():
    assert _cfg(3, 1, next_slot_features=True).next_slot_features
    with pytest.raises(ValueError, match="next_slot_features"):
        _cfg(3, 1, actor="features", next_slot_features=True)


def test_pooled_cloning_takes_the_systems_in_turn_each_with_its_own_constants():
    specs = [generate(3, 1, seed=0, gain_levels="transition"), generate(4, 2, seed=1)]
    cfg = _cfg(3, 1, pair_hidden=8, bc_rounds=2, bc_envs=2, bc_steps=4, bc_grad_steps=6)
    set_torch_threads(1)
    torch.manual_seed(0)
    actor = make_actor(cfg, specs[0])
    seen, mean = [], actor.mean

    def recording_mean(aoi, csi, system=None):
        seen.append((aoi.shape[1], system))
        return mean(aoi, csi, system)

    actor.mean = recording_mean
    stats = clone(actor, specs, cfg, seed=0)
    assert stats["rounds"] == 2 and stats["states"] == 2 * 2 * 2 * 4
    steps = seen[-6:]  # round 2's Adam steps, after its rollouts
    assert [n for n, _ in steps] == [3, 4, 3, 4, 3, 4]
    for n, system in steps:
        want = feature_constants(specs[n - 3])
        for name, value in zip(CONSTANTS, system):
            np.testing.assert_array_equal(value.numpy(), want[name])


@pytest.mark.slow
def test_a_learner_distilled_from_the_teacher_closes_most_of_the_greedys_gap_at_2_1():
    """Expert iteration on `generate(2, 1, 0)` transition, Scenario 2 (the greedy 1.0114x the
    optimum, the one-slot teacher 1.0019x): a few DAgger rounds from the one-slot teacher
    put the pair actor, exactly evaluated through its mapping, within 0.5% of the optimum."""
    spec = generate(2, 1, seed=0, gain_levels="transition")
    cfg = _cfg(2, 1, pair_hidden=32, bc_rounds=6, bc_envs=8, bc_steps=64, bc_grad_steps=300,
               bc_priority_weight=100.0)  # 1.0020x here (3 rounds of 200 steps: 1.0167x)
    set_torch_threads(1)
    torch.manual_seed(0)
    actor = make_actor(cfg, spec)
    clone(actor, [spec], cfg, seed=0)

    def mean(aoi, csi):
        with torch.no_grad():
            return actor.mean(torch.from_numpy(aoi), torch.from_numpy(csi)).numpy()

    mdp = CappedMDP(spec, 2, 30)
    optimal = mdp.solve()
    cost = mdp.evaluate(virtual_action_policy(mean, spec, 2, "pack"), v0=optimal.value).cost
    assert cost / optimal.cost <= 1.005


def test_card_optimum_is_cached_and_validates(tmp_path):
    spec = generate(2, 1, seed=1, gain_levels="transition")
    greedy = make_policy("greedy", spec, 2)
    cache = tmp_path / "optimum.json"
    first = card_optimum(spec, 2, greedy, cache=cache)
    assert first["aoi_cap"] == 30 and len(json.loads(cache.read_text())) == 1
    second = card_optimum(spec, 2, greedy, cache=cache)  # the solve read back
    assert second["optimal"] == first["optimal"] and second["greedy"] == first["greedy"]
    assert second["actor"] == pytest.approx(first["greedy"], rel=1e-6)  # the actor is the greedy
    assert 1.0 < first["greedy_ratio"] < 1.03
    card = {"id": "small-s2-n2-m1", "scenario": 2, "mapping": "pack", "n_sensors": 2,
            "n_channels": 1, "virtual_dim": 6, "system": spec.model_dump(mode="json")}
    parsed = Card.model_validate(card | {"optimum": first})
    assert isinstance(parsed.optimum, Optimum)
    assert json.loads(parsed.to_json())["optimum"]["optimal"] == first["optimal"]
    assert Card.model_validate(card).optimum is None  # optional
    with pytest.raises(ValueError, match="optimal"):
        Card.model_validate(card | {"optimum": first | {"optimal": -1.0}})
