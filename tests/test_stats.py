"""scara_fault.stats: the two-level (episodes and seeds) bootstrap of multi-seed results."""

from __future__ import annotations

import os

import numpy as np
import pytest

from scara_fault.stats import bootstrap_ci, difference_ci, improvement_probability, run_scores


def _rliable_metrics():  # type: ignore[no-untyped-def]
    """rliable's metrics (the train extra; required where CI sets SCARA_FAULT_REQUIRE_TRAIN=1)."""
    if os.environ.get("SCARA_FAULT_REQUIRE_TRAIN") == "1":
        from rliable import metrics
    else:
        metrics = pytest.importorskip("rliable.metrics")
    return metrics


def _runs(n: int, seed: int, episodes: int = 600, skill: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """``n`` runs on shared episodes: each episode has a difficulty all runs share, each
    run a skill of its own (seed-to-seed variance)."""
    rng = np.random.default_rng(seed)
    healthy = np.arange(episodes) < episodes // 2
    difficulty = rng.random(episodes)
    rows = []
    for _ in range(n):
        s = skill + 0.1 * rng.standard_normal()
        hit = rng.random(episodes) < np.clip(s - 0.5 * difficulty + 0.3, 0, 1)
        rows.append(np.where(healthy, 100.0 * (rng.random(episodes) < 0.98), 100.0 * hit * np.exp(-difficulty)))
    return np.stack(rows), healthy


@pytest.mark.parametrize("aggregate", ["mean", "iqm"])
def test_three_identical_copies_of_a_run_give_the_one_run_ci(aggregate: str) -> None:
    # A bootstrap that resamples each seed's episodes on its own narrows this by ~sqrt(3).
    one, healthy = _runs(1, 0)
    three = np.repeat(one, 3, axis=0)
    a = bootstrap_ci(one, healthy, aggregate=aggregate)  # type: ignore[arg-type]
    b = bootstrap_ci(three, healthy, aggregate=aggregate)  # type: ignore[arg-type]
    np.testing.assert_allclose(b, a, rtol=1e-12)
    assert a.high - a.low > 1.0  # a real interval: the episodes' noise
    base, _ = _runs(1, 7)
    np.testing.assert_allclose(difference_ci(three, base, healthy), difference_ci(one, base, healthy), rtol=1e-12)


def test_seed_variance_widens_the_interval() -> None:
    # Two seeds far apart on the same episodes: the CI must cover the spread of the seeds,
    # not only the episodes' noise of their mean.
    x, healthy = _runs(1, 0)
    far = np.vstack([x, np.where(healthy, x, 0.6 * x)])
    one = bootstrap_ci(x, healthy)
    both = bootstrap_ci(far, healthy)
    per_run = run_scores(far, healthy)
    assert both.high - both.low > 2.0 * (one.high - one.low)
    # A quarter of the resamples hold one seed twice: the interval reaches past both seeds.
    assert both.low < per_run.min() and both.high > per_run.max()


def test_paired_difference_is_exact_for_a_policy_with_itself_and_tighter_than_marginals() -> None:
    x, healthy = _runs(5, 1)
    d = difference_ci(x, x[:1], healthy)
    np.testing.assert_allclose(difference_ci(x[:1], x[:1], healthy), (0.0, 0.0, 0.0), atol=1e-12)
    # Shared episode difficulty cancels in the paired difference.
    y, _ = _runs(1, 2)
    paired = difference_ci(x, y, healthy)
    mx, my = bootstrap_ci(x, healthy), bootstrap_ci(y, healthy)
    assert paired.high - paired.low < (mx.high - mx.low) + (my.high - my.low)
    assert d.low <= d.value <= d.high


def test_probability_of_improvement_against_a_deterministic_baseline() -> None:
    x, healthy = _runs(5, 3)
    per_run = run_scores(x, healthy)
    base = np.full((1, x.shape[1]), 0.0)
    base[0, healthy] = 100.0
    base[0, ~healthy] = 2.0 * np.median(per_run) - 100.0  # the baseline's composite: the median run's
    p = improvement_probability(x, base, healthy)
    ref = run_scores(base, healthy)[0]
    assert p.value == pytest.approx(np.mean((per_run > ref) + 0.5 * (per_run == ref)))
    assert 0.0 <= p.low <= p.value <= p.high <= 1.0


def test_probability_of_improvement_is_rliables() -> None:
    metrics = _rliable_metrics()
    x, healthy = _runs(5, 6)
    y, _ = _runs(4, 8, skill=0.75)
    rx, ry = run_scores(x, healthy), run_scores(y, healthy)
    want = metrics.probability_of_improvement(rx[:, None], ry[:, None])
    assert improvement_probability(x, y, healthy).value == pytest.approx(want, abs=1e-12)
    assert improvement_probability(x, x, healthy).value == 0.5  # rliable's tie rule


def test_iqm_is_rliables_over_runs() -> None:
    metrics = _rliable_metrics()
    x, healthy = _runs(5, 4)
    per_run = run_scores(x, healthy)
    assert bootstrap_ci(x, healthy, aggregate="iqm").value == pytest.approx(metrics.aggregate_iqm(per_run[:, None]))
    for n in (1, 2, 3, 4, 7, 8):  # the trim for every count of runs
        xs, hs = _runs(n, 10 + n)
        pr = run_scores(xs, hs)
        assert bootstrap_ci(xs, hs, aggregate="iqm", resamples=10).value == pytest.approx(
            metrics.aggregate_iqm(pr[:, None])
        )
    assert bootstrap_ci(x, healthy, aggregate="iqm").value == pytest.approx(np.sort(per_run)[1:4].mean())


def test_bad_input_names_the_parameter() -> None:
    x, healthy = _runs(2, 5)
    with pytest.raises(ValueError, match="runs x episodes"):
        bootstrap_ci(x[0], healthy)
    with pytest.raises(ValueError, match="healthy must be a bool mask"):
        bootstrap_ci(x, healthy[:-1])
    with pytest.raises(ValueError, match="at least one healthy and one faulty"):
        bootstrap_ci(x, np.ones(x.shape[1], dtype=bool))
    with pytest.raises(ValueError, match="same episodes"):
        difference_ci(x, x[:, :-1], None)
    with pytest.raises(ValueError, match="resamples"):
        bootstrap_ci(x, healthy, resamples=0)
    with pytest.raises(ValueError, match="aggregate"):
        bootstrap_ci(x, healthy, aggregate="median")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="non-finite"):
        bootstrap_ci(np.full_like(x, np.nan), healthy)


def test_module_examples_run() -> None:
    import doctest

    import scara_fault.stats

    result = doctest.testmod(scara_fault.stats)
    assert result.attempted >= 2 and result.failed == 0
