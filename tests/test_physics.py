"""core.bler and core.access against hand-worked values and slow loop oracles."""

import numpy as np
import pytest
from scipy.stats import norm

from core.access import (decode, irc_sic_decoding, irc_sic_failure, oma_failure, sample_delivery,
                         sic_decoding, sic_failure)
from core.bler import block_error_rate
from core.mapping import Allocation
from oracles import irc_sic_failure_loop, sic_failure_loop

LEVELS = 10.0 ** np.arange(-8, 0)
P_MAX, NOISE = 10 ** ((23 - 30) / 10), 1e-9


def test_bler_known_values():
    # At snr = 2^rate - 1 capacity equals the rate: Q(0) = 1/2.
    assert block_error_rate(3.0) == pytest.approx(0.5, abs=1e-15)
    snr = 10.0
    v = (1 - (1 + snr) ** -2) * np.log2(np.e) ** 2
    expected = norm.sf((np.log2(1 + snr) - 2.0) / np.sqrt(v / 200))
    assert block_error_rate(snr) == pytest.approx(expected, rel=1e-12)
    assert block_error_rate(1.0, blocklength=100, rate=0.5) == pytest.approx(
        norm.sf((1 - 0.5) / np.sqrt(0.75 * np.log2(np.e) ** 2 / 100)), rel=1e-12)


def test_bler_edges_no_warnings():
    with np.errstate(divide="raise", over="raise", invalid="raise"):
        eps = block_error_rate(np.array([0.0, 1e-320, 1e-12, 1e300, np.finfo(float).max]))
    assert eps[0] == 1.0 and eps[1] == 1.0 and eps[2] == 1.0
    assert eps[3] == 0.0 and eps[4] == 0.0
    grid = block_error_rate(np.logspace(-10, 10, 2001))
    assert np.all(np.diff(grid) <= 0) and np.all((grid >= 0) & (grid <= 1))


def random_case(rng, n, m, batch=()):
    gains = LEVELS[rng.integers(0, len(LEVELS), (*batch, n, m))]
    channel = rng.integers(-1, m, (*batch, n))
    return gains, channel


def test_oma_matches_direct():
    rng = np.random.default_rng(0)
    gains, channel = random_case(rng, 7, 3, (5,))
    fail = oma_failure(gains, channel, P_MAX, NOISE)
    for b in range(5):
        for n in range(7):
            c = channel[b, n]
            want = 1.0 if c < 0 else block_error_rate(gains[b, n, c] * P_MAX / NOISE)
            assert fail[b, n] == pytest.approx(want, abs=1e-15)


@pytest.mark.parametrize("n,m,batch", [(1, 1, ()), (4, 2, (3,)), (9, 3, (2, 2)), (12, 5, (4,))])
def test_sic_against_loop(n, m, batch):
    rng = np.random.default_rng(n * 100 + m)
    for _ in range(20):
        gains, channel = random_case(rng, n, m, batch)
        power = rng.uniform(0, P_MAX, (*batch, n)) * (rng.random((*batch, n)) < 0.8)
        fail = sic_failure(gains, channel, power, NOISE)
        flat = fail.reshape(-1, n)
        for i, (g, c, p) in enumerate(zip(gains.reshape(-1, n, m), channel.reshape(-1, n),
                                          power.reshape(-1, n))):
            np.testing.assert_allclose(flat[i], sic_failure_loop(g, c, p, NOISE), atol=1e-12)


def test_sic_hand_worked_tie_and_order():
    # Two sensors, same channel, same received power: lower index decoded first.
    gains = np.array([[1e-3], [1e-3]])
    power = np.array([1e-6, 1e-6])  # received 1e-9 W each = noise
    fail = sic_failure(gains, np.array([0, 0]), power, NOISE)
    eps0 = block_error_rate(1e-9 / (1e-9 + NOISE))  # SINR 1/2
    eps1 = block_error_rate(1e-9 / NOISE)  # SINR 1 after cancellation
    assert fail[0] == pytest.approx(eps0, abs=1e-15)
    assert fail[1] == pytest.approx(1 - (1 - eps0) * (1 - eps1), abs=1e-15)
    # Stronger one first whatever the index; a zero-power sensor is unscheduled, no interference.
    gains = np.array([[1e-5], [1e-3], [1e-1]])
    fail = sic_failure(gains, np.array([0, 0, 0]), np.array([P_MAX, P_MAX, 0.0]), NOISE)
    assert fail[2] == 1.0
    e1 = block_error_rate(1e-3 * P_MAX / (1e-5 * P_MAX + NOISE))
    e0 = block_error_rate(1e-5 * P_MAX / NOISE)
    np.testing.assert_allclose(fail[:2], [1 - (1 - e1) * (1 - e0), e1], atol=1e-15)


@pytest.mark.parametrize("n,m,batch", [(1, 1, ()), (3, 2, (4,)), (6, 3, (2, 3)), (8, 4, (3,)),
                                       (5, 6, (2,))])
def test_irc_sic_against_loop(n, m, batch):
    rng = np.random.default_rng(7 * n + m)
    for _ in range(15):
        gains = LEVELS[rng.integers(0, len(LEVELS), (*batch, n, m))]
        power = rng.uniform(0, P_MAX, (*batch, n, m)) * (rng.random((*batch, n, m)) < 0.6)
        fail = irc_sic_failure(gains, power, NOISE).reshape(-1, n)
        for i, (g, p) in enumerate(zip(gains.reshape(-1, n, m), power.reshape(-1, n, m))):
            np.testing.assert_allclose(fail[i], irc_sic_failure_loop(g, p, NOISE), atol=1e-9)


def test_irc_single_channel_equals_sic():
    rng = np.random.default_rng(3)
    for _ in range(30):
        gains = LEVELS[rng.integers(0, 8, (6, 1))]
        power = rng.uniform(0, P_MAX, 6) * (rng.random(6) < 0.8)
        np.testing.assert_allclose(
            irc_sic_failure(gains, power[:, None], NOISE),
            sic_failure(gains, np.where(power > 0, 0, -1), power, NOISE), atol=1e-10)


def test_irc_tie_lower_index_and_global_chain():
    # Two sensors alone on their own channels with equal SNR 3.3: a tie, so sensor 0 first;
    # the chain is global, so sensor 1 also needs sensor 0's step to succeed.
    gains = np.full((2, 2), 1e-4)
    power = np.array([[3.3e-5, 0.0], [0.0, 3.3e-5]])
    d = irc_sic_decoding(gains, power, NOISE)
    assert list(d.order) == [0, 1]
    e = block_error_rate(3.3)
    assert 0.01 < e < 0.99
    np.testing.assert_allclose(d.failure(), [e, 1 - (1 - e) ** 2], atol=1e-13)
    # Identical signatures: the first SINR is a / (1 + a) < 1, a sure failure that stops
    # the decoder, so both fail.
    d = irc_sic_decoding(gains, np.full((2, 2), 1e-5), NOISE)
    assert d.order[0] == 0 and d.order[1] > 0
    np.testing.assert_array_equal(d.failure(), [1.0, 1.0])


def test_sample_delivery_frequencies_match_failure():
    rng = np.random.default_rng(5)
    gains = np.array([[1e-7, 1e-8], [1e-7, 1e-7], [1e-8, 1e-6]])
    b = 200_000
    alloc = Allocation(np.broadcast_to([0, 0, 1], (b, 3)),
                       np.broadcast_to([P_MAX, 0.25 * P_MAX, 3.2e-3], (b, 3)))
    radio = type("R", (), dict(p_max_w=P_MAX, noise_w=NOISE, blocklength=200, rate=2.0))
    d = decode(2, np.broadcast_to(gains, (b, 3, 2)), alloc, radio)
    delivered = sample_delivery(d, rng.random((b, 3)))
    expected = 1 - d.failure()[0]
    # binomial standard error <= 0.5 / sqrt(2e5) ~ 1.1e-3: 5 sigma
    np.testing.assert_allclose(delivered.mean(0), expected, atol=6e-3)
    assert 0.05 < expected.min() and expected.max() < 0.97  # the case is not degenerate


def test_bad_shapes_named():
    with pytest.raises(ValueError, match="channel"):
        oma_failure(np.ones((3, 2)), np.array([0, 1]), P_MAX, NOISE)
    with pytest.raises(ValueError, match="channel"):
        oma_failure(np.ones((3, 2)), np.array([0, 1, 2]), P_MAX, NOISE)
    with pytest.raises(ValueError, match="power"):
        irc_sic_failure(np.ones((3, 2)), np.ones((3, 3)), NOISE)


def test_alias_tables_reproduce_probabilities_exactly():
    from core.channel import alias_tables
    rng = np.random.default_rng(2)
    p = rng.dirichlet(np.ones(8), 500)
    p[:50] = np.eye(8)[rng.integers(0, 8, 50)]  # deterministic rows
    p[50:60, :4] = 0.0
    p[50:60] /= p[50:60].sum(1, keepdims=True)
    keep, alias = alias_tables(p)
    h = p.shape[1]
    mass = keep / h
    for k in range(h):  # the rejected part of column k goes to its alias
        np.add.at(mass, (np.arange(len(p)), alias[:, k]), (1 - keep[:, k]) / h)
    np.testing.assert_allclose(mass, p, atol=1e-14)


def test_markov_channels_follow_their_transitions():
    from core.channel import MarkovChannels
    rng = np.random.default_rng(3)
    transitions = rng.dirichlet(np.ones(8) * 0.5, (2, 2, 8))
    transitions[1, 1] = np.roll(np.eye(8), 1, axis=1)  # a deterministic cycle
    channels = MarkovChannels(transitions, LEVELS)
    draws = 100_000
    for level in (0, 5, 7):
        nxt = channels.step(np.full((draws, 2, 2), level), rng.random((draws, 2, 2)))
        for n in range(2):
            for m in range(2):
                freq = np.bincount(nxt[:, n, m], minlength=8) / draws
                p = transitions[n, m, level]
                sigma = np.sqrt(p * (1 - p) / draws)
                assert np.all(np.abs(freq - p) <= 5 * sigma + 1e-12)
    assert (nxt[:, 1, 1] == 0).all()  # level 7 -> 0 on the cycle


@pytest.mark.parametrize("gain", [1e9, 1e11, 1e20, 1e30])
def test_irc_sic_extreme_gains_against_exact_oracle(gain):
    # Accepted gains reach 1e30: R = I + H^T H then has a condition number far beyond float64
    # (a plain inverse raised "Singular matrix"). Equal signatures, one stronger sensor, and
    # random spreads over twelve decades, against the loop in 80-digit arithmetic.
    rng = np.random.default_rng(int(np.log10(gain)))
    cases = [(np.full((4, 2), gain), np.full((4, 2), 0.04)),
             (np.full((3, 2), gain), np.array([[0.2, 0.0], [0.02, 0.02], [0.0, 1e-12]]))]
    for _ in range(3):
        cases.append((gain * 10.0 ** rng.uniform(-12, 0, (5, 3)),
                      rng.uniform(0, P_MAX, (5, 3)) * (rng.random((5, 3)) < 0.7)))
    for gains, power in cases:
        fail = irc_sic_failure(gains, power, NOISE)
        np.testing.assert_allclose(fail, irc_sic_failure_loop(gains, power, NOISE, exact=True),
                                   atol=1e-9)
    # A batch is decided row by row: one extreme state never spoils the others.
    gains, power = (np.stack(x) for x in zip(*cases[2:]))
    np.testing.assert_allclose(irc_sic_failure(gains, power, NOISE),
                               [irc_sic_failure(g, p, NOISE) for g, p in cases[2:]], atol=1e-12)


def test_irc_sic_batch_mixing_ordinary_and_extreme_gains():
    # One batch, rows on both sides of the inverse/SVD switch: each as if alone, and the
    # ordinary rows as the float oracle has them.
    rng = np.random.default_rng(11)
    gains = LEVELS[rng.integers(0, len(LEVELS), (6, 5, 3))]
    gains[::2] *= 1e20
    power = rng.uniform(0, P_MAX, (6, 5, 3)) * (rng.random((6, 5, 3)) < 0.7)
    fail = irc_sic_failure(gains, power, NOISE)
    for i in range(6):
        np.testing.assert_allclose(fail[i], irc_sic_failure(gains[i], power[i], NOISE),
                                   atol=1e-12)
        if i % 2:
            np.testing.assert_allclose(fail[i], irc_sic_failure_loop(gains[i], power[i], NOISE),
                                       atol=1e-9)


@pytest.mark.parametrize("n, m, density", [(6, 3, 0.6), (10, 5, 0.6), (20, 10, 0.6),
                                           (50, 25, 1.0), (50, 25, 0.04)])
def test_irc_sic_equals_the_numpy_version(n, m, density):
    """The compiled IRC rounds (core.kernels.irc_sic) against the numpy rounds they replaced
    (tests/oracles.irc_sic_decoding_v1), batched and row by row, on both sides of the
    inverse/SVD switch: failure probabilities within 1e-12, the same order of every step that
    is not sure (within a block of sure steps the order follows SINRs equal up to rounding,
    and changes nothing), and the same deliveries from the same draws."""
    from core.access import _SURE
    from oracles import irc_sic_decoding_v1

    rng = np.random.default_rng(n + m)
    b = 40 if n < 50 else 16
    gains = LEVELS[rng.integers(0, len(LEVELS), (b, n, m))]
    gains[::4] *= 1e20
    power = rng.uniform(0, P_MAX, (b, n, m)) * (rng.random((b, n, m)) < density)
    got, want = irc_sic_decoding(gains, power, NOISE), irc_sic_decoding_v1(gains, power, NOISE)
    np.testing.assert_allclose(got.failure(), want.failure(), rtol=0, atol=1e-12)
    uncertain = want.step_eps >= _SURE
    np.testing.assert_array_equal(np.where(uncertain, got.order, 0),
                                  np.where(uncertain, want.order, 0))
    u = rng.random((b, n))
    np.testing.assert_array_equal(sample_delivery(got, u), sample_delivery(want, u))
    for i in range(0, b, 5):
        one = irc_sic_decoding(gains[i], power[i], NOISE)
        np.testing.assert_allclose(one.failure(), got.failure()[i], rtol=0, atol=1e-12)


def test_oma_kernels_equal_the_numpy_versions_bit_for_bit():
    """core.kernels.map_oma (the S1 sort mapping) and oma_eps (OMA's step errors) give the bits
    of the numpy versions they replaced (tests/oracles), with ties, infinities, NaN and -0.0
    among the actions, float32 actions, and M above and below N."""
    from types import SimpleNamespace

    from oracles import map_oma_v1, oma_eps_v1

    from core.access import failure_of
    from core.mapping import map_oma

    rng = np.random.default_rng(7)
    for n, m in ((1, 1), (7, 3), (3, 7), (50, 25)):
        action = np.round(rng.normal(size=(40, n)), 1)
        special = rng.random(action.shape)
        action[special < 0.04] = np.nan
        action[(special > 0.04) & (special < 0.08)] = np.inf
        action[(special > 0.08) & (special < 0.1)] = -np.inf
        action[(special > 0.1) & (special < 0.12)] = -0.0
        for a in (action, action.astype(np.float32), action.reshape(4, 10, n)):
            np.testing.assert_array_equal(map_oma(a, m, P_MAX).channel, map_oma_v1(a, m))
        gains, channel = random_case(rng, n, m, (40,))
        gains[:5] = 0.0
        want = oma_eps_v1(gains, channel, P_MAX, NOISE)
        np.testing.assert_array_equal(oma_failure(gains, channel, P_MAX, NOISE), want)
        radio = SimpleNamespace(p_max_w=P_MAX, noise_w=NOISE, blocklength=200, rate=2.0)
        np.testing.assert_array_equal(failure_of(1, gains, Allocation(channel, None), radio),
                                      want)


def test_kernel_error_rate_is_core_bler_bit_for_bit():
    """core.kernels.bler (scipy's ndtr through its C entry, the saturated ends skipped) gives
    the bits of core.bler.block_error_rate, near the saturation edges too."""
    import numba

    from core.kernels import below_band, bler, bler_args

    args = bler_args(200, 2.0)
    edges = [*args[2:], *below_band(200.0, 2.0, 1e-20)]
    snr = np.concatenate([[0.0, 1e-320, 1e300], np.logspace(-6, 8, 20001),
                          *[e * (1 + np.linspace(-1e-5, 1e-5, 2001)) for e in edges]])
    kernel = numba.njit(lambda x: [bler(v, *args) for v in x])
    np.testing.assert_array_equal(np.array(kernel(snr)), block_error_rate(snr))


@pytest.mark.parametrize("n, m, b", [(1, 1, 4), (10, 5, 200), (24, 2, 100), (50, 25, 60),
                                     (200, 3, 6)])
def test_sic_failure_and_delivery_equal_the_numpy_versions_bit_for_bit(n, m, b):
    """The compiled SIC steps, failure probabilities and draws (core.kernels) give the bits of
    the (..., N, N)-mask numpy versions they replaced (tests/oracles), in S2 and for S3's
    chain, power ties and unscheduled sensors included, and above 128 sensors (numpy's
    summation splits there)."""
    from oracles import failure_v1, sample_delivery_v1, sic_decoding_v1

    rng = np.random.default_rng(n * b)
    gains, channel = random_case(rng, n, m, (b,))
    power = rng.uniform(0, P_MAX, (b, n)) * (rng.random((b, n)) < 0.8)
    power[:, ::4] = power[:, :1]
    got, want = sic_decoding(gains, channel, power, NOISE), sic_decoding_v1(gains, channel, power,
                                                                             NOISE)
    for a, e in zip(got[:3], want[:3]):
        np.testing.assert_array_equal(a, e)
    u = rng.random((b, n))
    np.testing.assert_array_equal(got.failure(), failure_v1(want))
    np.testing.assert_array_equal(sample_delivery(got, u), sample_delivery_v1(want, u))
    s3 = irc_sic_decoding(gains, power[..., None] * (rng.random((b, n, m)) < 0.3), NOISE)
    np.testing.assert_array_equal(s3.failure(), failure_v1(s3))
    np.testing.assert_array_equal(sample_delivery(s3, u), sample_delivery_v1(s3, u))


def test_markov_step_equals_the_numpy_version():
    from core.channel import MarkovChannels
    from oracles import markov_step_v1

    rng = np.random.default_rng(4)
    transitions = rng.dirichlet(np.ones(8), (5, 3, 8))
    transitions[0, 0] = np.eye(8)
    channels = MarkovChannels(transitions, LEVELS)
    levels, u = rng.integers(0, 8, (40, 5, 3)), rng.random((40, 5, 3))
    np.testing.assert_array_equal(channels.step(levels, u), markov_step_v1(channels, levels, u))


@pytest.mark.parametrize("n, m, b", [(1, 1, 4), (7, 2, 50), (10, 5, 60), (24, 2, 40),
                                     (50, 25, 40), (128, 3, 6), (200, 3, 4)])
def test_the_env_s2_slot_kernel_equals_decode_then_sample(n, m, b):
    """core.kernels.sic_delivery (the env's fused S2 slot: channel groups, sparse
    interference sums) delivers exactly what sample_delivery(sic_decoding(...)) does, with
    power ties, zero powers, unscheduled sensors, uniforms on the error rates themselves, and
    on both sides of numpy's 8- and 128-term summation rules."""
    from core import kernels
    from core.access import UNSCHEDULED

    rng = np.random.default_rng(n * m + b)
    gains, channel = random_case(rng, n, m, (b,))
    power = rng.uniform(0, P_MAX, (b, n)) * (rng.random((b, n)) < 0.9)
    power[:, ::3] = power[:, :1]
    power = np.where(channel >= 0, power, 0.0)
    decoding = sic_decoding(gains, channel, power, NOISE)
    for u in (rng.random((b, n)), np.clip(decoding.step_eps, 0, 1)):
        want = sample_delivery(decoding, u)
        got = kernels.sic_delivery(gains, channel, power, NOISE, kernels.bler_args(200, 2.0),
                                   np.ascontiguousarray(u), UNSCHEDULED)
        np.testing.assert_array_equal(got, want)


def test_warm_compiles_every_signature_the_hot_paths_use():
    """After core.kernels.warm, the env's slots (S1-S3), the S1 mappings and decoding, the pack
    mapping, the greedy and a decision's expected cost compile nothing more (a fresh process:
    the service warms at start, so none of its decisions pays for a compilation)."""
    import subprocess
    import sys

    script = """
import numpy as np
from numba.core.registry import CPUDispatcher
from core import kernels
kernels.warm()
def signatures():
    return {name: len(f.signatures) for name, f in vars(kernels).items()
            if isinstance(f, CPUDispatcher)}
before = signatures()
from core.decision import Decider
from core.env import RemoteEstimationVectorEnv
from core.spec import generate
spec = generate(6, 3, seed=0)
for scenario in (1, 2, 3):
    env = RemoteEstimationVectorEnv(spec, scenario, 4, seed=0)
    env.reset()
    env.step(env.action_space.sample())
class Replay:
    def __init__(self, width):
        self.width = width
    def run(self, names, feed):
        return [np.zeros((1, self.width), dtype=np.float32)]
rng = np.random.default_rng(0)
aoi, csi = rng.integers(1, 9, (1, 6)), spec.gain_levels_array[rng.integers(0, 8, (1, 6, 3))]
for scenario, mapping, width in ((1, "proposed", 6), (1, "assign", 18), (2, "pack", 30),
                                 (3, "pack", 30)):
    decider = Decider(Replay(width), spec, scenario, mapping)
    decider.decide(aoi, csi, 0, "actor")
    decider.decide(aoi, csi, 0, "greedy")
after = signatures()
print({k: (before[k], after[k]) for k in after if after[k] != before[k]})
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         check=True, cwd=str(__import__("pathlib").Path(__file__).parents[1]))
    assert out.stdout.strip() == "{}", out.stdout
