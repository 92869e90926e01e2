"""The ``choice`` mapping (which sensor the greedy's packing visits first, checked by the exact
one-slot cost), its expert (core.teacher.ChoiceTeacher) and its learner's start."""

import numpy as np
import pytest

from core.mapping import (CHOICES, map_choice, raised_first, single_channel, to_allocation,
                          to_virtual, visit_first_plans)
from core.packing import plan
from core.plant import CostTable
from core.policies import make_policy
from core.spec import generate
from core.teacher import ChoiceTeacher


@pytest.fixture(scope="module")
def system():
    return generate(6, 3, seed=0, gain_levels="transition")


def _states(spec, rng, b=30):
    aoi = rng.integers(1, 12, (b, spec.n_sensors))
    csi = spec.gain_levels_array[rng.integers(0, spec.gain_levels_array.size,
                                              (b, spec.n_sensors, spec.n_channels))]
    return aoi, csi


def _oracle(spec, scenario, score, aoi, csi, costs, choices):
    """The mapping state by state: the greedy's plan, then core.packing.plan with each of the
    ``choices`` best-scored sensors' weight raised to 2 max + 1; the first of least cost."""
    greedy = make_policy("greedy", spec, scenario, costs)
    p_max = spec.radio.p_max_w
    out = []
    for b in range(len(aoi)):
        a, g = aoi[b:b + 1], csi[b:b + 1]
        best = greedy(a, g)
        best_cost = costs.expected_next(a, best.failure)[0]
        for j in np.argsort(-score[b], kind="stable")[:choices]:
            w = costs.weights(a).copy()
            w[0, j] = 2 * w.max() + 1
            c, p, f = plan(scenario, w, g, np.full(w.shape, p_max), spec.radio,
                           with_failure=True)
            cost = costs.expected_next(a, f)[0]
            if cost < best_cost:
                best, best_cost = single_channel(scenario, c, p, spec.n_channels, f), cost
        out.append((best, best_cost))
    return out


@pytest.mark.parametrize("scenario", [2, 3])
def test_choice_is_the_best_of_the_greedy_and_the_top_scored_visit_first_plans(system, scenario):
    rng = np.random.default_rng(scenario)
    n, m, radio = system.n_sensors, system.n_channels, system.radio
    costs = CostTable(system.plant_matrices())
    aoi, csi = _states(system, rng)
    score = rng.normal(size=aoi.shape)
    got = to_allocation(scenario, score, n, m, radio.p_max_w, "choice", csi=csi, radio=radio,
                        aoi=aoi, costs=costs)
    cost = costs.expected_next(aoi, got.failure)
    greedy = costs.expected_next(aoi, make_policy("greedy", system, scenario, costs)(
        aoi, csi).failure)
    assert (cost <= greedy).all() and (cost < greedy - 1e-9).any()  # it does find better plans
    for b, (want, want_cost) in enumerate(_oracle(system, scenario, score, aoi, csi, costs,
                                                  CHOICES)):
        np.testing.assert_allclose(got.power[b], want.power[0], rtol=1e-12, atol=0)
        if scenario == 2:
            np.testing.assert_array_equal(got.channel[b], want.channel[0])
        assert cost[b] == pytest.approx(want_cost, rel=1e-12)
    # the same numbers one state at a time and with any leading batch shape
    one = to_allocation(scenario, score[3], n, m, radio.p_max_w, "choice", csi=csi[3],
                        radio=radio, aoi=aoi[3], costs=costs)
    np.testing.assert_array_equal(one.power, got.power[3])
    np.testing.assert_array_equal(one.failure, got.failure[3])


def test_choice_needs_the_state_and_names_what_is_missing(system):
    n, m, radio = system.n_sensors, system.n_channels, system.radio
    aoi, csi = _states(system, np.random.default_rng(0), b=2)
    costs = CostTable(system.plant_matrices())
    for missing in ("aoi", "costs"):
        given = {"csi": csi, "radio": radio, "aoi": aoi, "costs": costs, missing: None}
        with pytest.raises(ValueError, match=missing):
            to_allocation(2, np.zeros((2, n)), n, m, radio.p_max_w, "choice", **given)
    with pytest.raises(ValueError, match="last dim"):
        to_allocation(2, np.zeros((2, n + 1)), n, m, radio.p_max_w, "choice", csi=csi,
                      radio=radio, aoi=aoi, costs=costs)
    with pytest.raises(ValueError, match="inverse"):
        to_virtual(2, make_policy("greedy", system, 2)(aoi, csi), n, m, radio.p_max_w, "choice")


@pytest.mark.parametrize("scenario", [2, 3])
def test_the_choice_teacher_is_the_mapping_with_every_sensor_and_labels_its_best(system,
                                                                               scenario):
    rng = np.random.default_rng(10 + scenario)
    n, m, radio = system.n_sensors, system.n_channels, system.radio
    costs = CostTable(system.plant_matrices())
    aoi, csi = _states(system, rng)
    teacher = ChoiceTeacher(system, scenario, costs)
    allocation, best = teacher.label(aoi, csi)
    cost = costs.expected_next(aoi, allocation.failure)
    every = map_choice(rng.normal(size=aoi.shape), scenario, n, m, csi, radio, aoi, costs,
                       choices=n)
    np.testing.assert_array_equal(costs.expected_next(aoi, every.failure), cost)
    # naming one best sensor is enough: the mapping with it alone reaches the teacher's cost
    one_hot = np.where(np.arange(n) == best.argmax(1)[:, None], 1.0, 0.0)
    named = map_choice(one_hot, scenario, n, m, csi, radio, aoi, costs, choices=1)
    np.testing.assert_allclose(costs.expected_next(aoi, named.failure), cost, rtol=1e-9)
    assert best.any(1).all() and not best.all(1).all()


def test_raised_first_raises_one_sensor_per_row_by_hand():
    weight = np.array([[1.0, 3.0, 2.0], [0.5, 0.0, 0.25]])
    raised = raised_first(weight, np.array([[-1, 0, 2], [1, 1, -1]]))
    np.testing.assert_array_equal(raised, [
        [[1.0, 3.0, 2.0], [7.0, 3.0, 2.0], [1.0, 3.0, 7.0]],
        [[0.5, 2.0, 0.25], [0.5, 2.0, 0.25], [0.5, 0.0, 0.25]]])
    # leading shapes broadcast: one weight row for a (2, 2) batch of choices
    assert raised_first(weight[0], np.zeros((2, 2, 1), dtype=int)).shape == (2, 2, 1, 3)


def test_the_visit_first_plans_are_the_packing_of_each_raised_row(system):
    rng = np.random.default_rng(5)
    costs = CostTable(system.plant_matrices())
    aoi, csi = _states(system, rng, b=4)
    sensors = np.array([[-1, 0, 3], [2, -1, 5], [1, 1, 1], [-1, -1, 4]])
    channel, power, failure, _ = visit_first_plans(2, aoi, csi, system.radio, costs, sensors)
    raised = raised_first(costs.weights(aoi), sensors)
    for b in range(4):
        for c in range(3):
            want = plan(2, raised[b, c][None], csi[b][None],
                        np.full((1, system.n_sensors), system.radio.p_max_w), system.radio,
                        with_failure=True)
            np.testing.assert_array_equal(channel[3 * b + c], want[0][0])
            np.testing.assert_array_equal(failure[3 * b + c], want[2][0])


def test_a_choice_actor_starts_at_the_urgency_order(system):
    torch = pytest.importorskip("torch")
    from training.actors import PairActor

    n, m, radio = system.n_sensors, system.n_channels, system.radio
    costs = CostTable(system.plant_matrices())
    aoi, csi = _states(system, np.random.default_rng(3))
    actor = PairActor(system, 2, "choice", hidden=8)
    with torch.no_grad():
        score = actor.mean(torch.as_tensor(aoi, dtype=torch.float32),
                           torch.as_tensor(csi, dtype=torch.float32)).numpy()
    assert score.shape == (len(aoi), n)
    urgency = costs.weights(aoi)
    np.testing.assert_array_equal(np.argsort(-score, kind="stable")[:, :CHOICES],
                                  np.argsort(-urgency, kind="stable")[:, :CHOICES])


def test_the_choice_mapping_and_its_expert_go_together():
    pytest.importorskip("torch")
    from training.ppo import PPOConfig
    from training.recipes import compose_generalist, config

    common = dict(scenario=2, n_sensors=4, n_channels=2, actor="pairs")
    for mapping, expert in (("pack", "choice"), ("choice", "greedy"), ("choice", "teacher")):
        with pytest.raises(ValueError, match="expert"):
            PPOConfig.build(**common, mapping=mapping, expert=expert).finalize()
    with pytest.raises(ValueError, match="expert_coef"):
        PPOConfig.build(**common, mapping="choice", expert="choice", expert_coef=0.1).finalize()
    PPOConfig.build(**common, mapping="choice", expert="none").finalize()
    # recipe ours picks the mapping's own expert, per system and across systems alike
    assert config("ours", 2, 4, 2, mapping="choice").finalize().cloning.expert == "choice"
    run = compose_generalist(2, mapping="choice", sensors_range=(2, 4), channels_range=(1, 2))
    assert run.cfg.cloning.expert == "choice" and run.cfg.mapping == "choice"
