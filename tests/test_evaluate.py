"""core.evaluate's batch-means interval, the one the evaluation CLI and the client report."""

import numpy as np
import pytest
from scipy import stats

from clients.simulate import _mean_ci
from core.evaluate import batch_means_half_width, evaluate_policy
from core.policies import make_policy
from core.spec import generate


def _by_hand(x, batches):
    usable = len(x) - len(x) % batches
    means = x[:usable].reshape(batches, -1, *x.shape[1:]).mean(1).ravel()
    return stats.t.ppf(0.975, means.size - 1) * stats.sem(means)


@pytest.mark.parametrize("shape, batches", [((1000,), 20), ((1013, 3), 20), ((9,), 20)])
def test_half_width_is_the_student_t_interval_of_the_batch_means(shape, batches):
    x = np.random.default_rng(0).gamma(2.0, size=shape)
    want = _by_hand(x, max(2, min(batches, shape[0] // 2)))
    assert batch_means_half_width(x, batches) == pytest.approx(want, rel=1e-12)


def test_diverging_runs_have_an_infinite_half_width():
    x = np.ones(100)
    x[50] = np.inf
    assert batch_means_half_width(x) == np.inf


def test_the_client_reports_the_same_interval_and_none_for_short_runs():
    x = np.random.default_rng(1).normal(10.0, 1.0, 2000)
    mean, ci = _mean_ci(x)
    half = _by_hand(x, 20)
    assert mean == pytest.approx(x.mean()) and ci == pytest.approx([mean - half, mean + half])
    assert _mean_ci(x[:39]) == (pytest.approx(x[:39].mean()), None)
    x[7] = np.inf
    assert _mean_ci(x)[1] is None


def test_progress_counts_every_slot_once():
    spec = generate(3, 2, seed=0)
    calls = []
    evaluate_policy(spec, 1, make_policy("round_robin", spec, 1), slots=250, progress=calls.append)
    assert calls == [100, 100, 50]
