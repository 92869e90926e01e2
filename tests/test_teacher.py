"""core.teacher: its candidates, and its exact cost on tiny systems against the greedy and the
optimum (core.optimal)."""

import itertools

import numpy as np
import pytest

from core.optimal import CappedMDP
from core.packing import POWER_LEVELS
from core.policies import make_policy
from core.spec import generate
from core.teacher import Teacher

pytestmark = pytest.mark.usefixtures("one_blas_thread")  # 2 busy cores: BLAS threads only wait


def _states(spec, b=16, seed=0):
    """A batch of random AoI (B, N) in 1..6 and CSI (B, N, M) on the spec's gain levels."""
    rng = np.random.default_rng(seed)
    n, m = spec.n_sensors, spec.n_channels
    return rng.integers(1, 7, (b, n)), rng.choice(spec.gain_levels_array, (b, n, m))


@pytest.mark.parametrize("scenario", [2, 3])
def test_candidates_start_with_the_greedy_and_stay_in_its_action_set(scenario):
    spec = generate(4, 2, 0, gain_levels="transition")
    teacher = Teacher(spec, scenario)
    aoi, csi = _states(spec)
    base = teacher.greedy(aoi, csi)
    channel, power = teacher.candidates(aoi, csi, base)
    n, m = 4, 2
    assert channel.shape == power.shape == (16, 1 + n + n * m * POWER_LEVELS + 1 + 2 * n, n)
    greedy_power = base.power if scenario == 2 else base.power.max(-1)
    np.testing.assert_array_equal(power[:, 0], greedy_power)
    levels = spec.radio.p_max_w / 2.0 ** np.arange(POWER_LEVELS)
    on = channel >= 0
    assert ((channel >= -1) & (channel < m)).all()
    assert np.isclose(power[on][:, None], levels).any(-1).all()  # the greedy's power levels
    assert (power[~on] == 0).all()


@pytest.mark.parametrize("scenario", [2, 3])
def test_a_shortlist_of_one_is_the_greedy(scenario):
    spec = generate(4, 2, 0, gain_levels="transition")
    aoi, csi = _states(spec)
    greedy = make_policy("greedy", spec, scenario)(aoi, csi)
    ours = Teacher(spec, scenario, keep=1)(aoi, csi)
    np.testing.assert_array_equal(ours.power, greedy.power)
    if scenario == 2:
        np.testing.assert_array_equal(ours.channel, greedy.channel)


def test_rollouts_pick_a_plan_no_worse_in_one_slot_than_the_cost_they_estimate():
    """Scenario 3 end to end: the allocation is one channel per sensor, and with no rollout
    slots its exact one-slot cost is the least over the candidates (<= the greedy's)."""
    spec = generate(4, 2, 0, gain_levels="transition")
    aoi, csi = _states(spec)
    teacher = Teacher(spec, 3, rollout_slots=0, keep=64)
    chosen = teacher(aoi, csi)
    assert ((chosen.power > 0).sum(-1) <= 1).all()
    greedy = teacher.greedy(aoi, csi)
    ours, theirs = (teacher.costs.expected_next(aoi, a.failure) for a in (chosen, greedy))
    assert (ours <= theirs * (1 + 1e-12)).all() and (ours < theirs).any()
    with_rollouts = Teacher(spec, 3, rollout_slots=2, rollouts=4)(aoi, csi)
    assert ((with_rollouts.power > 0).sum(-1) <= 1).all()


def test_at_two_sensors_the_one_slot_best_reaches_the_exact_one_slot_best():
    """(2,1) seed 0 Scenario 2, AoI cap 12: every action is one candidate move from the
    greedy's plan or its repacks, so the teacher without rollouts is the lookahead on
    horizon_cost(greedy, 1) (up to ties and the cap, which it does not see), and below the
    greedy; with 8 rollouts of one slot it is closer to the optimum still."""
    spec = generate(2, 1, 0, gain_levels="transition")
    mdp = CappedMDP(spec, 2, 12)
    opt = mdp.solve()
    law = mdp.policy_law(make_policy("greedy", spec, 2, mdp.costs))
    greedy = mdp.evaluate(law=law, v0=opt.value).cost
    myopic = mdp.evaluate_table(mdp.improve(mdp.horizon_cost(law, 1))).cost
    one_slot = mdp.evaluate(Teacher(spec, 2, rollout_slots=0, costs=mdp.costs), v0=opt.value).cost
    rolled = mdp.evaluate(Teacher(spec, 2, rollout_slots=1, rollouts=8, keep=4,
                                  costs=mdp.costs), v0=opt.value).cost
    assert one_slot == pytest.approx(myopic, rel=1e-4)
    assert opt.cost <= rolled < one_slot < greedy
    assert rolled / opt.cost < 1.0015 < one_slot / opt.cost


def test_at_three_sensors_on_one_channel_the_teacher_costs_less_than_the_greedy():
    """(3,1) seed 0, both evaluated exactly on the same MDP with the AoI capped at 4 (a cost
    far from the K = 20 one, but the same for both; the greedy's gap is largest at (3,1))."""
    spec = generate(3, 1, 0, gain_levels="transition")
    mdp = CappedMDP(spec, 2, 4)
    greedy = mdp.evaluate(make_policy("greedy", spec, 2, mdp.costs)).cost
    teacher = mdp.evaluate(Teacher(spec, 2, rollout_slots=0, costs=mdp.costs)).cost
    assert teacher < greedy * 0.99


def test_enumerated_candidates_are_every_plan_and_do_better_at_three_sensors():
    """Where (1 + M L)^N is at most ``enumerate_up_to``, the candidates are the greedy's plan
    and every plan of its action set, once each; at (3,1) seed 0 (AoI cap 4) the one-slot
    best over them costs less than over the neighbourhood, exactly."""
    spec = generate(3, 1, 0, gain_levels="transition")
    assert Teacher(spec, 2, enumerate_up_to=124).every_plan is None
    teacher = Teacher(spec, 2, rollout_slots=0, enumerate_up_to=125)
    aoi, csi = _states(spec)
    base = teacher.greedy(aoi, csi)
    channel, power = teacher.candidates(aoi, csi, base)
    assert channel.shape == power.shape == (16, 1 + 5 ** 3, 3)
    np.testing.assert_array_equal(channel[:, 0], base.channel)
    plans = [tuple(zip(c.tolist(), p.tolist())) for c, p in zip(channel[3, 1:], power[3, 1:])]
    levels = spec.radio.p_max_w / 2.0 ** np.arange(POWER_LEVELS)
    per_sensor = [(-1, 0.0)] + [(0, float(p)) for p in levels]
    assert sorted(plans) == sorted(itertools.product(per_sensor, repeat=3))
    mdp = CappedMDP(spec, 2, 4)
    every = mdp.evaluate(Teacher(spec, 2, rollout_slots=0, costs=mdp.costs,
                                 enumerate_up_to=125)).cost
    around = mdp.evaluate(Teacher(spec, 2, rollout_slots=0, costs=mdp.costs)).cost
    assert every < around
