"""core.packing against a slow loop oracle, and the greedy's guarantees built on it."""

import numpy as np
import pytest

from core.access import decode, sic_decoding
from core.mapping import single_channel
from core.packing import pack, plan, plan_failure
from core.policies import make_policy
from core.spec import generate
from oracles import irc_sic_decoding_v1, pack_v2, plan_v1, plan_v2, sic_failure_loop


def pack_loop(weight, csi, levels, radio, allowed=None):
    """One row, plain loops: the documented packing rule, read literally."""
    n, m = csi.shape
    groups = [[] for _ in range(m)]  # (sensor, power) per channel
    channel, power = np.full(n, -1), np.zeros(n)
    order = sorted(range(n), key=lambda s: (-weight[s], s))
    for s in order:
        best, best_rise = None, 0.0
        for c in range(m):
            if allowed is not None and not allowed[s, c]:
                continue
            base = _group_value(groups[c], c, weight, csi, radio)
            for lvl in levels[s]:
                rise = _group_value(groups[c] + [(s, lvl)], c, weight, csi, radio) - base
                if rise > best_rise + 1e-9 * weight[s]:
                    best, best_rise = (c, lvl), rise
        if best is not None:
            groups[best[0]].append((s, best[1]))
            channel[s], power[s] = best
    return channel, power


def _group_value(group, c, weight, csi, radio):
    """sum (1 - f_k) w_k of one channel's SIC group, with the oracle's SIC decoder."""
    if not group:
        return 0.0
    n = csi.shape[0]
    ch, pw = np.full(n, -1), np.zeros(n)
    for s, p in group:
        ch[s], pw[s] = 0, p
    fail = sic_failure_loop(csi[:, [c]], ch, pw, radio.noise_w, radio.blocklength, radio.rate)
    return float(sum((1 - fail[s]) * weight[s] for s, _ in group))


@pytest.mark.parametrize("family", ["paper", "transition"])
def test_pack_matches_loop_oracle(family):
    spec = generate(6, 3, seed=3, gain_levels=family)
    radio = spec.radio
    rng = np.random.default_rng(11)
    b, n, m = 30, 6, 3
    csi = spec.gain_levels_array[rng.integers(0, 8, (b, n, m))]
    weight = rng.lognormal(0, 2, (b, n))
    levels = radio.p_max_w / 2.0 ** rng.integers(0, 4, (b, n, 3))
    allowed = rng.random((b, n, m)) < 0.8
    channel, power = pack(weight, csi, levels, radio, allowed)
    for i in range(b):
        want_c, want_p = pack_loop(weight[i], csi[i], levels[i], radio, allowed[i])
        np.testing.assert_array_equal(channel[i], want_c)
        np.testing.assert_allclose(power[i], want_p)


@pytest.mark.parametrize("scenario", [2, 3])
@pytest.mark.parametrize("family", ["paper", "transition"])
def test_noma_greedy_never_worse_than_the_oma_assignment(scenario, family):
    """Per slot, the S2/S3 greedy's expected cost reduction >= the S1 greedy's assignment's
    (a valid S2/S3 allocation), under the scenario's own decoder."""
    spec = generate(8, 4, seed=5, gain_levels=family)
    rng = np.random.default_rng(scenario)
    aoi = rng.integers(1, 8, (50, 8))
    csi = spec.gain_levels_array[rng.integers(0, 8, (50, 8, 4))]
    noma, oma = make_policy("greedy", spec, scenario), make_policy("greedy", spec, 1)
    weight = noma.urgency(aoi)
    got = noma(aoi, csi)
    a1 = oma(aoi, csi)
    as_noma = a1 if scenario == 2 else type(a1)(None, np.where(
        a1.channel[..., None] == np.arange(4), spec.radio.p_max_w, 0.0))

    def value(alloc):
        return ((1 - decode(scenario, csi, alloc, spec.radio).failure()) * weight).sum(-1)

    assert (value(got) >= value(as_noma) * (1 - 1e-8)).all()  # ties within core.packing.TIE


@pytest.mark.parametrize("n, m, family", [(6, 3, "paper"), (6, 3, "transition"),
                                          (10, 5, "paper"), (10, 5, "transition"),
                                          (24, 2, "paper"), (24, 2, "transition"),
                                          (50, 25, "paper")])
def test_pack_equals_the_numpy_version_bit_for_bit(family, n, m):
    """The compiled packing (core.kernels.pack) returns exactly what the numpy version did
    (tests/oracles.pack_v2): same channels, same powers, for batches and each row alone,
    masks, weight ties and zeros, zero powers, and groups of 8 and more (N / M = 12), where
    numpy's summation order changes with the batch's largest group."""
    spec = generate(n, m, seed=n + m, gain_levels=family)
    radio = spec.radio
    rng = np.random.default_rng(n * m)
    b = 60 if n < 50 else 12
    levels_of = spec.gain_levels_array
    csi = levels_of[rng.integers(0, len(levels_of), (b, n, m))]
    weight = rng.lognormal(0, 2, (b, n))
    weight[: b // 4] = np.round(weight[: b // 4])  # ties, zeros
    weight[b // 4: b // 3] *= 1e-300  # tiny weights
    cap = radio.p_max_w * rng.uniform(0.05, 1.0, (b, n))
    cap[-2:, ::3] = 0.0
    levels = cap[..., None] / 2.0 ** np.arange(4)
    for allowed in (None, rng.random((b, n, m)) < 0.7):
        channel, power = pack(weight, csi, levels, radio, allowed)
        want_c, want_p = pack_v2(weight, csi, levels, radio, allowed)
        np.testing.assert_array_equal(channel, want_c)
        np.testing.assert_array_equal(power, want_p)
        for i in range(0, b, 4):
            one = None if allowed is None else allowed[i:i + 1]
            want = pack_v2(weight[i:i + 1], csi[i:i + 1], levels[i:i + 1], radio, one)
            for got, exp in zip(pack(weight[i:i + 1], csi[i:i + 1], levels[i:i + 1], radio,
                                     one), want):
                np.testing.assert_array_equal(got, exp)


@pytest.mark.parametrize("family", ["paper", "transition"])
def test_pack_candidate_bound_is_above_every_rise(family):
    """The bound by which core.kernels.pack skips candidates, weight x its own SIC step's
    success, is at least the candidate's rise of its group's value (the loop oracle's), for
    random groups of 1-9 members with the new sensor at each of 4 power levels."""
    from core.kernels import _own_sinr, bler, bler_args
    spec = generate(10, 1, seed=3, gain_levels=family)
    radio = spec.radio
    rng = np.random.default_rng(7)
    args = bler_args(radio.blocklength, radio.rate)
    gains = spec.gain_levels_array
    for _ in range(60):
        real = int(rng.integers(1, 10))
        ids = np.sort(rng.choice(10, real, replace=False))
        weight = rng.lognormal(0, 2, 10)
        csi = gains[rng.integers(0, gains.size, (10, 1))]
        powers = radio.p_max_w * rng.uniform(0.05, 1.0, 10)
        s, others = ids[int(rng.integers(real))], [i for i in ids]
        others.remove(s)
        base = _group_value([(i, powers[i]) for i in others], 0, weight, csi, radio)
        for level in radio.p_max_w / 2.0 ** np.arange(4):
            group = sorted([(i, powers[i]) for i in others] + [(s, level)])
            rx = np.array([csi[i, 0] * p for i, p in group])
            rise = _group_value(group, 0, weight, csi, radio) - base
            at = int(np.searchsorted(ids, s))
            bound = 1.0 - bler(_own_sinr(rx, at, real, radio.noise_w), *args)
            assert rise <= weight[s] * bound + 1e-12 * weight.sum()


@pytest.mark.parametrize("eps, want", [((5e-10, 0.0), 0), ((2.5e-9, 0.0), 1),
                                       ((1.5e-9, 6e-10), 0), ((2.5e-9, 6e-10), 1)])
def test_pack_early_stop_keeps_the_tie_rule(eps, want):
    """The packing's early stop (a rise within TIE of the sensor's whole weight decides the
    scan) picks what the full scan does: one sensor, channel c failing with ``eps[c]`` at full
    power; rises within TIE (1e-9 of the weight) of the best tie to the lower channel."""
    from scipy.optimize import brentq

    from core.bler import block_error_rate
    radio = generate(2, 2, seed=0).radio
    cap = radio.p_max_w

    def gain(e):  # the gain whose SNR at full power fails with probability e (0: surely ok)
        if e == 0.0:
            return 1e-3
        snr = brentq(lambda x: np.log(block_error_rate(x, radio.blocklength, radio.rate) / e),
                     1.0, 20.0, xtol=1e-14)
        return snr * radio.noise_w / cap

    csi = np.array([[[gain(eps[0]), gain(eps[1])]]])
    weight = np.array([[3.0]])
    levels = np.array([[[cap, cap / 2]]])
    channel, _ = pack(weight, csi, levels, radio)
    assert channel[0, 0] == want
    np.testing.assert_array_equal(channel, pack_v2(weight, csi, levels, radio)[0])


@pytest.mark.parametrize("scenario", [2, 3])
@pytest.mark.parametrize("n, m", [(10, 5), (50, 25)])
def test_greedy_equals_the_numpy_version(scenario, n, m):
    """The S2/S3 greedy on the compiled kernels decides exactly as on the numpy ones
    (tests/oracles: pack_v2, irc_sic_decoding_v1, via plan_v1), batched and row by row, with
    failure probabilities within 1e-12 of the numpy decoder's."""
    spec = generate(n, m, seed=1)
    rng = np.random.default_rng(n + scenario)
    b = 30 if n < 50 else 6
    aoi = rng.integers(1, 30, (b, n))
    csi = spec.gain_levels_array[rng.integers(0, 8, (b, n, m))]
    greedy = make_policy("greedy", spec, scenario)
    got = greedy(aoi, csi)
    weight = greedy.urgency(aoi)
    channel, power = plan_v1(scenario, weight, csi, spec.radio.p_max_w, spec.radio)
    want = single_channel(scenario, channel, power, m)
    np.testing.assert_array_equal(got.power, want.power)
    if scenario == 2:
        np.testing.assert_array_equal(got.channel, want.channel)
        old = sic_decoding(csi, channel, power, spec.radio.noise_w).failure()
    else:
        old = irc_sic_decoding_v1(csi, want.power, spec.radio.noise_w).failure()
    np.testing.assert_allclose(got.failure, old, rtol=0, atol=1e-12)
    for i in range(0, b, 3):
        one = greedy(aoi[i:i + 1], csi[i:i + 1])
        np.testing.assert_array_equal(one.power[0], got.power[i])
        np.testing.assert_allclose(one.failure[0], got.failure[i], rtol=0, atol=1e-12)


@pytest.mark.parametrize("scenario", [2, 3])
@pytest.mark.parametrize("n, m, family", [(6, 3, "transition"), (10, 5, "paper"),
                                          (20, 10, "paper")])
def test_plan_equals_its_previous_version_bit_for_bit(scenario, n, m, family):
    """plan (both plans decoded in one batched call, failure probabilities attached) returns
    exactly what the version of tests/oracles.plan_v1 did, and its failures are the decoder's
    on the chosen plan, for a batch and for each row alone."""
    spec = generate(n, m, seed=n, gain_levels=family)
    radio = spec.radio
    rng = np.random.default_rng(n + scenario)
    b = 24
    levels_of = spec.gain_levels_array
    csi = levels_of[rng.integers(0, len(levels_of), (b, n, m))]
    weight = rng.lognormal(0, 2, (b, n))
    cap = radio.p_max_w * rng.uniform(0.05, 1.0, (b, n))
    allowed = rng.random((b, n, m)) < 0.8
    channel, power, failure = plan(scenario, weight, csi, cap, radio, allowed, with_failure=True)
    want_c, want_p = plan_v1(scenario, weight, csi, cap, radio, allowed)
    np.testing.assert_array_equal(channel, want_c)
    np.testing.assert_array_equal(power, want_p)
    np.testing.assert_array_equal(failure, plan_failure(scenario, csi, channel, power, radio))
    for i in range(0, b, 5):
        one = plan(scenario, weight[i:i + 1], csi[i:i + 1], cap[i:i + 1], radio,
                   allowed[i:i + 1], with_failure=True)
        for got, want in zip(one, (channel, power, failure)):
            np.testing.assert_array_equal(got[0], want[i])


@pytest.mark.parametrize("scenario", [2, 3])
@pytest.mark.parametrize("n, m, b, family", [(2, 1, 7, "paper"), (6, 3, 24, "transition"),
                                             (10, 5, 24, "paper"), (50, 25, 4, "paper")])
def test_plan_in_two_compiled_calls_equals_its_composition_bit_for_bit(scenario, n, m, b,
                                                                       family):
    """plan (core.kernels.plan_start, the solver, plan_finish) returns the bits of the
    composition of pack, assign and plan_failure it replaced (tests/oracles.plan_v2), weights
    of zero, equal weights, zero caps and masks with no channel included, batched and row by
    row."""
    spec = generate(n, m, seed=n + 1, gain_levels=family)
    radio = spec.radio
    rng = np.random.default_rng(7 * n + scenario)
    levels_of = spec.gain_levels_array
    csi = levels_of[rng.integers(0, len(levels_of), (b, n, m))]
    weight = rng.lognormal(0, 2, (b, n))
    weight[0, :2] = 0.0
    weight[1] = 1.0
    cap = radio.p_max_w * rng.uniform(0.05, 1.0, (b, n))
    cap[2, 0] = 0.0
    allowed = rng.random((b, n, m)) < 0.8
    allowed[3, 1:] = False
    for mask in (allowed, None):
        got = plan(scenario, weight, csi, cap, radio, mask, with_failure=True)
        want = plan_v2(scenario, weight, csi, cap, radio, mask, with_failure=True)
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g, w)
        for i in range(0, b, 3):
            one = plan(scenario, weight[i:i + 1], csi[i:i + 1], cap[i:i + 1], radio,
                       None if mask is None else mask[i:i + 1], with_failure=True)
            ref = plan_v2(scenario, weight[i:i + 1], csi[i:i + 1], cap[i:i + 1], radio,
                          None if mask is None else mask[i:i + 1], with_failure=True)
            for g, w in zip(one, ref):
                np.testing.assert_array_equal(g, w)
