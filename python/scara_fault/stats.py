"""Statistics for comparing policies trained with several seeds on shared test episodes.

The benchmark's design: each *run* (one training seed of a recipe, or the one run of a
deterministic baseline) is scored on the *same* test episodes. The uncertainty of a
result then has two sources, the seeds and the episodes, and a bootstrap that resamples
only one of them is too kind:

- resampling each run's episodes independently treats seeds as extra data: three
  identical copies of one run would narrow the CI by about ``sqrt(3)``;
- resampling only runs (rliable's stratified bootstrap over tasks) ignores that a
  few hundred episodes estimate each run's score with noise of its own.

Every function here draws, per bootstrap resample, one set of episode indices (with
replacement, within the healthy and the faulty class, shared by every run and every
policy, so differences are *paired*) and, after them, the runs (with replacement, per
policy). Three identical copies of a run give exactly the one-run CI. The aggregates
over runs are those of Agarwal et al., "Deep RL at the edge of the statistical precipice"
(NeurIPS 2021) as their library rliable defines them: the mean, the interquartile mean
of the run-level scores (``rliable.metrics.aggregate_iqm``: scipy's 25 % trimmed mean)
and the probability of improvement (``rliable.metrics.probability_of_improvement``: the
Mann-Whitney statistic of the run-level scores, ties counting 1/2). Both are computed
here for thousands of resamples at once (vectorised; tests/test_stats.py checks them
against rliable's functions), so this module needs only NumPy.

A run's score on a suite is the composite of :func:`scara_fault.benchmark.composite`
(the healthy and the faulty class means, weighted ``healthy_weight`` and the rest), or,
without a class mask, the plain mean of its episode values (a controller's RMSE).

>>> import numpy as np
>>> healthy = np.array([True, True, False, False])
>>> run = np.array([[100.0, 100.0, 80.0, 0.0]])
>>> bootstrap_ci(run, healthy, resamples=200).value
70.0
>>> bootstrap_ci(np.repeat(run, 3, axis=0), healthy, resamples=200) == bootstrap_ci(run, healthy, resamples=200)
True
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Literal, NamedTuple

import numpy as np

__all__ = ["AGGREGATES", "Estimate", "bootstrap_ci", "difference_ci", "improvement_probability", "run_scores"]

#: How the run-level scores of one policy are aggregated: their mean, or rliable's
#: interquartile mean (the mean of the middle 50 % of the runs).
AGGREGATES = ("mean", "iqm")
Aggregate = Literal["mean", "iqm"]
#: Resamples per vectorised block (memory: runs x block x episodes floats).
_BLOCK = 100


class Estimate(NamedTuple):
    """A point estimate with its bootstrap percentile interval."""

    value: float
    low: float
    high: float


def _check(scores: np.ndarray, healthy: np.ndarray | None, name: str) -> tuple[np.ndarray, np.ndarray | None]:
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 2 or s.shape[0] < 1 or s.shape[1] < 1:
        raise ValueError(f"{name} must be a (runs x episodes) matrix with at least one of each; got shape {s.shape}")
    if not np.all(np.isfinite(s)):
        raise ValueError(f"{name} holds a non-finite score")
    if healthy is None:
        return s, None
    h = np.asarray(healthy)
    if h.dtype != bool or h.shape != (s.shape[1],):
        raise ValueError(f"healthy must be a bool mask of {s.shape[1]} episodes; got {h.dtype} of shape {h.shape}")
    if h.all() or not h.any():
        raise ValueError("healthy must mark at least one healthy and one faulty episode (the composite needs both)")
    return s, h


def run_scores(scores: np.ndarray, healthy: np.ndarray | None = None, healthy_weight: float = 0.5) -> np.ndarray:
    """Each run's score (one per row of ``scores``, a runs x episodes matrix): the
    composite ``healthy_weight * mean(healthy) + (1 - healthy_weight) * mean(faulty)``
    with the class mask ``healthy``, the plain mean without one."""
    s, h = _check(scores, healthy, "scores")
    if h is None:
        return s.mean(axis=1)
    return healthy_weight * s[:, h].mean(axis=1) + (1.0 - healthy_weight) * s[:, ~h].mean(axis=1)


def _aggregate(values: np.ndarray, how: Aggregate) -> np.ndarray:
    """Aggregate the last axis (runs) of ``values``."""
    if how == "mean":
        return values.mean(axis=-1)
    if how == "iqm":
        # scipy.stats.trim_mean(v, 0.25): drop int(0.25 n) of the sorted values at each end.
        n = values.shape[-1]
        cut = int(0.25 * n)
        return np.sort(values, axis=-1)[..., cut : n - cut].mean(axis=-1)
    raise ValueError(f"aggregate = {how!r}: expected one of {list(AGGREGATES)}")


def _episode_blocks(healthy: np.ndarray | None, n: int, resamples: int, rng: np.random.Generator) -> list:
    """The episode indices of every resample, in blocks: within each class (or over all
    episodes without a mask). Drawn before any run index, so the draws depend only on
    the episodes, not on how many runs there are."""
    groups = [np.arange(n)] if healthy is None else [np.flatnonzero(healthy), np.flatnonzero(~healthy)]
    blocks = []
    for start in range(0, resamples, _BLOCK):
        b = min(_BLOCK, resamples - start)
        blocks.append([g[rng.integers(0, g.size, size=(b, g.size))] for g in groups])
    return blocks


def _resampled(s: np.ndarray, healthy: np.ndarray | None, blocks: list, healthy_weight: float) -> Iterator[np.ndarray]:
    """Per block: each run's score on each resample's episodes, shape (block, runs)."""
    for idx in blocks:
        if healthy is None:
            yield s[:, idx[0]].mean(axis=-1).T
        else:
            h, f = (s[:, i].mean(axis=-1).T for i in idx)
            yield healthy_weight * h + (1.0 - healthy_weight) * f


def _runs(values: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``values`` (resamples x runs) with the runs of each resample drawn with replacement."""
    b, r = values.shape
    pick = rng.integers(0, r, size=(b, r))
    return np.take_along_axis(values, pick, axis=1)


def _interval(point: float, boots: np.ndarray, confidence: float) -> Estimate:
    a = 100.0 * (1.0 - confidence) / 2.0
    lo, hi = np.percentile(boots, [a, 100.0 - a])
    return Estimate(float(point), float(lo), float(hi))


def _check_options(resamples: int, confidence: float, healthy_weight: float) -> None:
    if isinstance(resamples, bool) or not isinstance(resamples, int | np.integer) or not 1 <= resamples <= 10**6:
        raise ValueError(f"resamples = {resamples!r}: expected an int in [1, 1000000]")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence = {confidence!r}: expected a value in (0, 1)")
    if not 0.0 <= healthy_weight <= 1.0:
        raise ValueError(f"healthy_weight = {healthy_weight!r}: expected a value in [0, 1]")


def bootstrap_ci(
    scores: np.ndarray,
    healthy: np.ndarray | None = None,
    *,
    aggregate: Aggregate = "mean",
    resamples: int = 2000,
    seed: int = 0,
    confidence: float = 0.95,
    healthy_weight: float = 0.5,
) -> Estimate:
    """One policy's score, aggregated over its runs (``aggregate``: the mean or the
    IQM of :func:`run_scores`), with a percentile CI from resampling the shared
    episodes (within each class) and the runs."""
    _check_options(resamples, confidence, healthy_weight)
    s, h = _check(scores, healthy, "scores")
    rng = np.random.default_rng(seed)
    point = float(_aggregate(run_scores(s, h, healthy_weight), aggregate))
    blocks = _episode_blocks(h, s.shape[1], resamples, rng)
    boots = np.concatenate([_aggregate(_runs(v, rng), aggregate) for v in _resampled(s, h, blocks, healthy_weight)])
    return _interval(point, boots, confidence)


def _pair(x: np.ndarray, y: np.ndarray, healthy: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    sx, h = _check(x, healthy, "x")
    sy, _ = _check(y, healthy, "y")
    if sx.shape[1] != sy.shape[1]:
        raise ValueError(f"x and y must be scored on the same episodes; got {sx.shape[1]} and {sy.shape[1]}")
    return sx, sy, h


def difference_ci(
    x: np.ndarray,
    y: np.ndarray,
    healthy: np.ndarray | None = None,
    *,
    aggregate: Aggregate = "mean",
    resamples: int = 2000,
    seed: int = 0,
    confidence: float = 0.95,
    healthy_weight: float = 0.5,
) -> Estimate:
    """``aggregate(x) - aggregate(y)`` for two policies scored on the same episodes
    (``x``: runs x episodes, ``y``: its own runs x the same episodes; a deterministic
    baseline has one run), paired: each resample scores both on the same episodes,
    and draws each policy's runs on its own."""

    def diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return _aggregate(a, aggregate) - _aggregate(b, aggregate)

    return _paired(x, y, healthy, diff, resamples, seed, confidence, healthy_weight)


def improvement_probability(
    x: np.ndarray,
    y: np.ndarray,
    healthy: np.ndarray | None = None,
    *,
    resamples: int = 2000,
    seed: int = 0,
    confidence: float = 0.95,
    healthy_weight: float = 0.5,
) -> Estimate:
    """The probability that a run of ``x`` scores above a run of ``y`` (rliable's
    probability of improvement over one task: ``P(X > Y) + P(X = Y) / 2`` over every
    pair of runs), with the paired two-level bootstrap of :func:`difference_ci`. Against
    a deterministic baseline (one run) it is the fraction of ``x``'s seeds that beat it."""
    return _paired(x, y, healthy, _improvement, resamples, seed, confidence, healthy_weight)


def _paired(
    x: np.ndarray,
    y: np.ndarray,
    healthy: np.ndarray | None,
    stat: Callable[[np.ndarray, np.ndarray], np.ndarray],
    resamples: int,
    seed: int,
    confidence: float,
    healthy_weight: float,
) -> Estimate:
    """``stat`` of two policies' run scores (rows: resamples, columns: runs), on the
    same resampled episodes for both, each policy's runs drawn on its own."""
    _check_options(resamples, confidence, healthy_weight)
    sx, sy, h = _pair(x, y, healthy)
    rng = np.random.default_rng(seed)
    point = float(stat(run_scores(sx, h, healthy_weight)[None], run_scores(sy, h, healthy_weight)[None])[0])
    blocks = _episode_blocks(h, sx.shape[1], resamples, rng)
    pairs = zip(_resampled(sx, h, blocks, healthy_weight), _resampled(sy, h, blocks, healthy_weight), strict=True)
    boots = [stat(_runs(vx, rng), _runs(vy, rng)) for vx, vy in pairs]
    return _interval(point, np.concatenate(boots), confidence)


def _improvement(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per row: the Mann-Whitney ``U / (n m)`` of ``a`` over ``b`` (runs on the last axis),
    ``P(A > B) + P(A = B) / 2`` (rliable: 1/2 when both hold the same scores, which
    this formula gives too)."""
    d = a[:, :, None] - b[:, None, :]
    return ((d > 0) + 0.5 * (d == 0)).mean(axis=(1, 2))
