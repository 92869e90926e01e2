"""The ``value`` mapping (a one-step lookahead over the whole action set) and its learner,
``training.value`` (an after-state critic)."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.access import decode, delivery_law  # noqa: E402
from core.mapping import (VALUE_MAX_ACTIONS, VALUE_MAX_SENSORS, action_count,  # noqa: E402
                          action_set, to_allocation, to_virtual, virtual_dim)
from core.optimal import CappedMDP  # noqa: E402
from core.plant import CostTable  # noqa: E402
from core.policies import make_policy, virtual_action_policy  # noqa: E402
from core.spec import generate  # noqa: E402


def _states(spec, rng, b):
    aoi = rng.integers(1, 12, (b, spec.n_sensors))
    levels = spec.gain_levels_array
    csi = levels[rng.integers(0, levels.size, (b, spec.n_sensors, spec.n_channels))]
    return aoi, csi


@pytest.mark.parametrize("scenario,n,m", [(1, 3, 2), (2, 3, 1), (3, 3, 1), (3, 2, 2)])
def test_value_mapping_is_the_least_expected_value_action(scenario, n, m):
    """State by state, action by action: each action decoded alone, its outcome law, the
    least expected value (first on ties) and its failure probabilities."""
    spec = generate(n, m, seed=3, gain_levels="transition")
    radio, rng = spec.radio, np.random.default_rng(scenario)
    aoi, csi = _states(spec, rng, 12)
    csi[7] = csi[2]  # one CSI, two value rows: decoded once, judged apart
    q = rng.normal(size=(12, 2**n))
    q[0] = 0.0  # every action ties: the first (no sensor scheduled; in S1, the first assignment)
    got = to_allocation(scenario, q, n, m, radio.p_max_w, "value", csi=csi, radio=radio)
    acts = action_set(scenario, n, m, radio.p_max_w)
    assert len(acts.power) == action_count(scenario, n, m)
    for b in range(12):
        best, keep = np.inf, None
        for a in range(len(acts.power)):
            dec = decode(scenario, csi[b], acts[a], radio)
            value = float(delivery_law(dec.failure(), dec.chain) @ q[b])
            if value < best:
                best, keep = value, (a, dec.failure())
        np.testing.assert_array_equal(got.power[b], acts[keep[0]].power)
        if scenario != 3:
            np.testing.assert_array_equal(got.channel[b], acts[keep[0]].channel)
        np.testing.assert_allclose(got.failure[b], keep[1], rtol=0, atol=1e-12)
    assert (got.power[0] == acts[0].power).all()
    one = to_allocation(scenario, q[5], n, m, radio.p_max_w, "value", csi=csi[5], radio=radio)
    np.testing.assert_array_equal(one.power, got.power[5])


def test_the_optimums_own_after_state_values_give_the_optimum():
    """Fed the optimum's relative value after each outcome, the mapping is an optimal policy:
    its exact cost is the optimum's (the action set is the optimum's own)."""
    spec = generate(2, 1, seed=1, gain_levels="transition")
    mdp = CappedMDP(spec, 2, aoi_cap=12)
    optimum = mdp.solve()
    policy = virtual_action_policy(mdp.after_values(optimum.value[0]), spec, 2, "value")
    assert mdp.evaluate(policy).cost == pytest.approx(optimum.cost, rel=1e-6)
    greedy = mdp.evaluate(make_policy("greedy", spec, 2)).cost
    assert greedy > optimum.cost * 1.001  # the system leaves the greedy something to miss


def test_value_mapping_limits_and_errors():
    spec = generate(3, 1, seed=0)
    radio = spec.radio
    assert virtual_dim(2, 3, 1, "value") == 8
    with pytest.raises(ValueError, match="n_sensors.*VALUE_MAX_SENSORS"):
        virtual_dim(2, VALUE_MAX_SENSORS + 1, 1, "value")
    assert action_count(2, 4, 2) > VALUE_MAX_ACTIONS
    with pytest.raises(ValueError, match="n_channels.*VALUE_MAX_ACTIONS"):
        virtual_dim(2, 4, 2, "value")
    aoi, csi = _states(spec, np.random.default_rng(0), 2)
    with pytest.raises(ValueError, match="action: expected last dim 8"):
        to_allocation(2, np.zeros((2, 7)), 3, 1, radio.p_max_w, "value", csi=csi, radio=radio)
    with pytest.raises(ValueError, match="csi"):
        to_allocation(2, np.zeros((2, 8)), 3, 1, radio.p_max_w, "value")
    with pytest.raises(ValueError, match="no inverse"):
        to_virtual(2, make_policy("greedy", spec, 2)(aoi, csi), 3, 1, radio.p_max_w, "value")
    with pytest.raises(ValueError):  # the cached action set is read-only
        action_set(2, 3, 1, radio.p_max_w).power[0, 0] = 1.0


# ---- the learner ------------------------------------------------------------------------


def test_critic_graph_builds_the_after_states():
    """forward(aoi, csi)[o] is value(after-state of outcome o, csi), the features reading
    log(J(min(tau, cap)) / J(1)) and the nearest gain level one-hot."""
    torch = pytest.importorskip("torch")
    from training.value import AfterStateCritic, ValueConfig
    spec = generate(2, 1, seed=0, gain_levels="transition")
    costs = CostTable(spec.plant_matrices())
    critic = AfterStateCritic(spec, costs, ValueConfig(hidden=8, aoi_cap=5))
    aoi = torch.tensor([[1.0, 4.0], [5.0, 2.0]])
    csi = torch.tensor(spec.gain_levels_array[[[[0], [3]], [[7], [7]]]], dtype=torch.float32)
    out = critic(aoi, csi)
    want = torch.stack([critic.value(torch.tensor([[2.0, 5.0], [1.0, 5.0], [2.0, 1.0], [1.0, 1.0]]),
                                     csi[0].expand(4, -1, -1)),
                        critic.value(torch.tensor([[5.0, 3.0], [1.0, 3.0], [5.0, 1.0], [1.0, 1.0]]),
                                     csi[1].expand(4, -1, -1))])
    torch.testing.assert_close(out, want)
    x = critic.features(torch.tensor([[7.0, 3.0]]), csi[:1])
    log_j = costs.log_cost(np.array([[5, 3]])) - costs.log_cost(np.array([[1, 1]]))
    np.testing.assert_allclose(x[0, :2].numpy(), log_j[0], rtol=1e-5)
    np.testing.assert_array_equal(x[0, 2:].numpy(), np.eye(8)[[0, 3]].reshape(-1))
    between = csi[:1] * 1.1  # a gain between two levels reads as the nearer one
    np.testing.assert_array_equal(critic.features(torch.tensor([[7.0, 3.0]]), between)[0, 2:],
                                  x[0, 2:])


@pytest.mark.slow
def test_learned_critic_beats_the_greedy_exactly_and_exports(tmp_path):
    """A short learning run (about a tenth of the shipped one's slots) on a (2,1) transition
    system: its lookahead costs less than the greedy, exactly; the exported ONNX actor decides
    as the torch critic does, and the service's registry serves it."""
    pytest.importorskip("torch")
    from core.artifact import open_session
    from service.registry import LoadedModel
    from service.settings import Settings
    from training.value import ValueConfig, export, learn, lookahead_policy
    spec = generate(2, 1, seed=1, gain_levels="transition")
    cfg = ValueConfig(envs=32, slots=800, epochs=10, td_rounds=3)
    critic, history = learn(spec, 2, cfg, log=lambda line: None)
    assert len(history) == 1 and history[0]["mean_cost"] > 0
    mdp = CappedMDP(spec, 2, aoi_cap=20)
    learned = mdp.evaluate(lookahead_policy(critic, spec, 2)).cost
    greedy = mdp.evaluate(make_policy("greedy", spec, 2)).cost
    assert learned < greedy
    folder = export(critic, spec, 2, cfg, history, "small-s2value-n2-m1", tmp_path,
                    evaluate=False)
    session = open_session(folder / "actor.onnx")
    onnx_policy = virtual_action_policy(
        lambda aoi, csi: session.run(["action"], {"aoi": aoi, "csi": csi})[0], spec, 2, "value")
    aoi, csi = _states(spec, np.random.default_rng(4), 64)
    a, b = onnx_policy(aoi, csi), lookahead_policy(critic, spec, 2)(aoi, csi)
    assert (a.channel == b.channel).mean() >= 0.95  # float32 graph vs torch: near-ties may flip
    model = LoadedModel(folder, Settings(models_dir=str(tmp_path)))
    decision = model.decide(aoi, csi, 0, "actor")
    assert decision.failure.shape == (64, 2) and np.isfinite(decision.expected_cost).all()
    with pytest.raises(FileExistsError):
        export(critic, spec, 2, cfg, history, "small-s2value-n2-m1", tmp_path, evaluate=False)


@pytest.mark.slow
def test_value_cli_trains_exports_and_names_bad_settings(tmp_path):
    pytest.importorskip("torch")
    from training.value import main
    folder = main(["--sensors", "2", "--channels", "1", "--id", "v-n2-m1", "--models-dir",
                   str(tmp_path / "models"), "--out", str(tmp_path / "run"), "--no-evaluate",
                   "--set", "envs=4", "--set", "slots=120", "--set", "epochs=1",
                   "--set", "td_rounds=1", "--set", "mc_horizon=20"])
    assert (folder / "actor.onnx").exists() and (tmp_path / "run" / "critic.pt").exists()
    with pytest.raises(SystemExit, match="--set slots: expected int"):
        main(["--id", "x", "--set", "slots=many"])
    with pytest.raises(SystemExit, match="--set nope: not a ValueConfig field"):
        main(["--id", "x", "--set", "nope=1"])
    with pytest.raises(SystemExit, match="error: n_sensors.*VALUE_MAX_SENSORS"):
        main(["--id", "x", "--sensors", "12", "--channels", "1", "--models-dir",
              str(tmp_path / "m2")])
