"""core.optimal: the exact optimum against hand-worked cases, brute force, simulation and the
independent solver's figures (shared/notes/optimum.md)."""

import itertools
import json

import numpy as np
import pytest

from core.access import decode
from core.bler import block_error_rate
from core.evaluate import evaluate_policy
from core.mapping import Allocation
from core.access import delivery_law
from core.optimal import CappedMDP, cap_change, main, round_robin_period
from core.policies import make_policy
from core.spec import Channel, Plant, SystemSpec, generate


pytestmark = pytest.mark.usefixtures("one_blas_thread")  # 2 busy cores: BLAS threads only wait


@pytest.fixture(scope="module")
def small():
    """generate(2, 1, seed=0) on transition channels, the notes' (2,1) system."""
    return generate(2, 1, 0, gain_levels="transition")


def _brute_law(step_eps, chain, order):
    """Law of the delivered set by enumerating every step's success or failure (2^N cases):
    a sensor is delivered iff its step and every earlier step of its chain succeed (an
    unscheduled sensor's step has eps 1 and comes last)."""
    n = len(step_eps)
    law = np.zeros(2**n)
    for ok in itertools.product((False, True), repeat=n):
        p = np.prod([1 - e if o else e for e, o in zip(step_eps, ok)])
        delivered = [ok[i] and all(ok[j] for j in range(n) if chain[j] == chain[i]
                                   and order[j] < order[i]) for i in range(n)]
        law[sum(1 << i for i in range(n) if delivered[i])] += p
    return law


@pytest.mark.parametrize("scenario", [1, 2, 3])
def test_delivery_law_is_the_brute_force_law(scenario):
    rng = np.random.default_rng(scenario)
    spec = generate(4, 2, 0, gain_levels="transition")
    radio = spec.radio
    gains = rng.choice(spec.gain_levels_array, (64, 4, 2))
    channel = rng.integers(-1, 2, (64, 4))
    power = np.where(channel >= 0, radio.p_max_w / 2.0 ** rng.integers(0, 3, (64, 4)), 0.0)
    if scenario == 3:
        power = power[..., None] * (channel[..., None] == np.arange(2))
    dec = decode(scenario, gains, Allocation(channel, power), radio)
    law = delivery_law(dec.failure(), dec.chain)
    np.testing.assert_allclose(law.sum(-1), 1.0, atol=1e-12)
    for b in range(64):
        np.testing.assert_allclose(law[b], _brute_law(dec.step_eps[b], dec.chain[b], dec.order[b]),
                                   atol=1e-12)


def _one_sensor(a=1.2):
    """One scalar plant on one channel with two levels (eps 0.81 and 0.003 at p_max)."""
    levels = [1.3894954943731388e-08, 1.9306977288832496e-08]
    return SystemSpec(channel=Channel(gain_levels=levels,
                                      transitions=[[[[0.7, 0.3], [0.4, 0.6]]]]),
                      plants=[Plant(A=[[a]], C=[[1.0]], W=[[1.0]], V=[[1.0]])])


def _hand_cost(spec, a, cap):
    """The one-sensor average cost worked by hand: renewal of the AoI on the channel chain.

    Scalar plant: the prior P solves P = a^2 P - a^2 P^2 / (P + 1) + 1, i.e.
    P^2 - a^2 P - 1 = 0; the posterior is
    p = P / (P + 1) and J(tau) = a^(2 tau) p + sum_{i < tau} a^(2i). With s_g = 1 - eps_g the
    success probability at level g, pi the channel's stationary law and D_s, D_f the diagonals of
    s and 1 - s: P(tau = k) = pi D_s (P D_f)^(k-1) 1 for k < K, and the rest at K.
    """
    a2 = a * a
    prior = (a2 + np.sqrt(a2 * a2 + 4)) / 2  # the positive root of P^2 - a^2 P - 1 = 0
    post = prior / (prior + 1)
    j = [a2**t * post + sum(a2**i for i in range(t)) for t in range(cap + 1)]
    trans = spec.transitions_array[0, 0]
    snr = spec.gain_levels_array * spec.radio.p_max_w / spec.radio.noise_w
    s = 1 - block_error_rate(snr, spec.radio.blocklength, spec.radio.rate)
    w, vecs = np.linalg.eig(trans.T)
    pi = np.real(vecs[:, np.argmax(np.real(w))])
    pi /= pi.sum()
    probs, row = [], pi * s
    for _ in range(1, cap):
        probs.append(row.sum())
        row = (row @ trans) * (1 - s)
    probs.append(1 - sum(probs))
    return float(np.dot(probs, j[1:]))


@pytest.mark.parametrize("scenario", [1, 2])
def test_one_sensor_one_channel_by_hand(scenario):
    spec, cap = _one_sensor(), 25
    mdp = CappedMDP(spec, scenario, cap)
    sol = mdp.solve(tol=1e-10)
    assert sol.cost == pytest.approx(_hand_cost(spec, 1.2, cap), rel=1e-9)
    if scenario == 2:  # the optimum sends at full power in every state
        full = int(np.flatnonzero(mdp.actions().power == spec.radio.p_max_w)[0])
        assert (sol.policy == full).all()


def test_costs_and_next_states_by_hand(small):
    mdp = CappedMDP(small, 1, 5)
    assert mdp.aoi.shape == (25, 2) and mdp.aoi[7].tolist() == [2, 3]
    table = mdp.costs.table
    assert mdp.cost[7] == pytest.approx(table[0, 2] + table[1, 3])
    w = np.random.default_rng(0).random((mdp.n_channel_states, 25))
    after = [np.broadcast_to(x, (len(w), 5, 5)).reshape(len(w), 25) for x in mdp._successors(w)]
    for t, (t0, t1) in enumerate(mdp.aoi):  # outcome bit n: sensor n delivered -> AoI 1
        for o, (n0, n1) in enumerate([(t0 + 1, t1 + 1), (1, t1 + 1), (t0 + 1, 1), (1, 1)]):
            nxt = (min(n0, 5) - 1) * 5 + min(n1, 5) - 1
            np.testing.assert_array_equal(after[o][:, t], w[:, nxt])
    g, t = mdp.state_index(np.array([[2, 9]]), mdp.csi[[11]])
    assert g.tolist() == [11] and mdp.aoi[t[0]].tolist() == [2, 5]


def test_channel_expectation_is_the_product_chain():
    spec = generate(1, 2, 0, gain_levels="transition")  # two pairs
    mdp = CappedMDP(spec, 2, 3)
    v = np.random.default_rng(1).random((2, 64, 3))
    p = spec.transitions_array
    product = np.kron(p[0, 0], p[0, 1])  # levels (pair 0, pair 1), pair 1 fastest: g's order
    np.testing.assert_allclose(mdp.expect(v), product @ v, rtol=1e-12)


@pytest.mark.parametrize("scenario", [1, 2, 3])
def test_optimum_is_never_above_a_policy(small, scenario):
    mdp = CappedMDP(small, scenario, 12)
    opt = mdp.solve()
    lo = opt.bounds[0]
    assert mdp.evaluate_table(opt.policy).cost == pytest.approx(opt.cost, rel=1e-6)
    for name in ("greedy", "persistent", "round_robin"):
        period = round_robin_period(2, 1) if name == "round_robin" else 1
        cost = mdp.evaluate(make_policy(name, small, scenario, mdp.costs), period).cost
        assert lo <= cost * (1 + 1e-9), name


def test_lookahead_on_the_greedy_improves_it(small):
    mdp = CappedMDP(small, 2, 12)
    opt = mdp.solve()
    greedy = mdp.evaluate(make_policy("greedy", small, 2, mdp.costs))
    step = mdp.evaluate_table(mdp.improve(greedy.value[0])).cost
    assert opt.bounds[0] <= step * (1 + 1e-9) and step <= greedy.cost * (1 + 1e-7)
    again = mdp.evaluate_table(mdp.improve(opt.value[0])).cost  # the optimum is a fixed point
    assert again == pytest.approx(opt.cost, rel=1e-6)


def test_horizon_cost_grows_by_the_average_cost(small):
    mdp = CappedMDP(small, 2, 12)
    law = mdp.policy_law(make_policy("greedy", small, 2, mdp.costs))
    np.testing.assert_array_equal(mdp.horizon_cost(law, 1), np.broadcast_to(mdp.cost, (64, 144)))
    step = mdp.horizon_cost(law, 81) - mdp.horizon_cost(law, 80)
    np.testing.assert_allclose(step, mdp.evaluate(law=law).cost, rtol=1e-6)


def test_stationary_law_is_the_dense_chains_and_prices_the_average_cost(small):
    """The stationary share of each state under a policy: the left eigenvector of the dense
    (G T) x (G T) chain built state by state, and its mean cost is the policy's exact cost
    (and the performance difference: the optimum's advantages, so weighted, are the gap)."""
    mdp = CappedMDP(small, 2, 6)
    opt = mdp.solve(tol=1e-10)
    law = mdp.policy_law(make_policy("greedy", small, 2, mdp.costs))
    share = mdp.stationary(law)
    g, t = mdp.n_channel_states, mdp.n_aoi_states
    p = np.zeros((g * t, g * t))
    channel = np.kron(small.transitions_array[0, 0], small.transitions_array[1, 0])
    for gi, ti, o in itertools.product(range(g), range(t), range(mdp.n_outcomes)):
        nxt = mdp.after_index()[ti, o]
        p[gi * t + ti, np.arange(g) * t + nxt] += law[0, gi, o, ti] * channel[gi]
    w, v = np.linalg.eig(p.T)
    dense = np.real(v[:, np.argmin(np.abs(w - 1))])
    np.testing.assert_allclose(share.reshape(-1), dense / dense.sum(), atol=1e-9)
    greedy = mdp.evaluate(law=law, tol=1e-10).cost
    assert (share * mdp.cost).sum() == pytest.approx(greedy, rel=1e-8)
    h = mdp.expect(opt.value[0][None])[0]  # E[V*(tau', g') | g] after each after-state
    after = h[:, mdp.after_index()]  # (G, T, O)
    q = np.einsum("gao,gto->gta", mdp.action_laws(), after)
    advantage = np.einsum("got,gto->gt", law[0], after) - q.min(-1)
    assert (share * advantage).sum() == pytest.approx(greedy - opt.cost, rel=1e-5)
    np.testing.assert_array_equal(mdp.table_law(opt.policy)[0, 3, :, 5],
                                  mdp.action_laws()[3, opt.policy[3, 5]])
    with pytest.raises(ValueError, match="^law: "):
        mdp.stationary(np.concatenate([law, law]))


@pytest.mark.parametrize("seed, channels, scenario, optimal, greedy", [
    (0, "transition", 2, 18.693, 18.907),
    (0, "paper", 1, 17.767, 17.801),
])
def test_notes_figures_at_two_sensors(seed, channels, scenario, optimal, greedy):
    spec = generate(2, 1, seed, gain_levels=channels)
    mdp = CappedMDP(spec, scenario, 30)
    opt = mdp.solve()
    assert round(opt.cost, 3) == optimal
    assert round(mdp.evaluate(make_policy("greedy", spec, scenario, mdp.costs)).cost, 3) == greedy
    assert 0 <= cap_change(mdp, opt) < 1e-4


def _agrees(exact, sim, slack=1.5):
    half = (sim.ci95[1] - sim.ci95[0]) / 2
    assert abs(sim.mean - exact) <= slack * half, (exact, sim)


def test_optimal_policy_simulated_agrees(small):
    mdp = CappedMDP(small, 2, 30)
    opt = mdp.solve()
    sim = evaluate_policy(small, 2, mdp.table_policy(opt.policy), slots=1_500, seed=3,
                          num_envs=32)
    _agrees(opt.cost, sim)


@pytest.mark.parametrize("name, scenario", [("greedy", 2), ("round_robin", 1)])
def test_policy_evaluation_agrees_with_simulation(small, name, scenario):
    mdp = CappedMDP(small, scenario, 30)
    policy = make_policy(name, small, scenario, mdp.costs)
    period = round_robin_period(2, 1) if name == "round_robin" else 1
    exact = mdp.evaluate(policy, period).cost
    _agrees(exact, evaluate_policy(small, scenario, policy, slots=1_500, seed=5, num_envs=32))


def test_cap_check_bounds_the_raised_optimum(small):
    mdp = CappedMDP(small, 2, 8)
    opt = mdp.solve()
    change = cap_change(mdp, opt, by=4)
    raised = mdp.raised(4).solve().cost
    assert opt.cost <= raised * (1 + 1e-7) and raised <= opt.cost * (1 + change) * (1 + 1e-7)
    assert change > 1e-3  # K = 8 is too small here: the check says so


def test_cli_json_and_model(tmp_path, small, capsys):
    from standin import write_model

    path = tmp_path / "sys.json"
    small.save(path)
    write_model(tmp_path / "models", "tiny-s2", 2, 2, 1, spec=small)
    assert main(["--system", str(path), "--scenario", "2", "--aoi-cap", "10", "--raise-cap", "2",
                 "--model", "tiny-s2", "--models", str(tmp_path / "models"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["optimal"] <= min(report["greedy"], report["tiny-s2"])
    assert report["ratio"] == pytest.approx(report["greedy"] / report["optimal"])
    assert set(report["cap_check"]["relative_change"]) == {"optimal", "greedy", "tiny-s2"}
    assert report["optimal"] <= report["lookahead"] <= report["greedy"] * (1 + 1e-7)


def test_cli_errors_name_the_limit_and_the_field(tmp_path, small):
    big = tmp_path / "big.json"
    generate(4, 2, 0).save(big)
    with pytest.raises(SystemExit, match="MAX_STATES"):
        main(["--system", str(big), "--scenario", "1"])
    path = tmp_path / "sys.json"
    small.save(path)
    with pytest.raises(SystemExit, match="--model: s1-n10-m5 is for scenario 1"):
        main(["--system", str(path), "--scenario", "2", "--model", "s1-n10-m5"])
    with pytest.raises(ValueError, match="MAX_WORK"):
        CappedMDP(generate(3, 1, 0, gain_levels="transition"), 2, 30).action_laws()
    with pytest.raises(SystemExit, match="aoi_cap"):
        main(["--system", str(path), "--scenario", "2", "--aoi-cap", "1"])
