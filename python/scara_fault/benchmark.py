"""Benchmark supervisors against the analytic FTC on a scenario suite.

``evaluate(policy, suite)`` runs every episode of a suite (``scara_fault.suites``)
through the native vector env and returns one :class:`EpisodeMetrics` per episode;
``summarize`` aggregates them with 95 % bootstrap confidence intervals;
``run_benchmark`` does both for several policies and writes CSV, Markdown and plots.
The console script ``scara-fault benchmark`` wraps ``run_benchmark``.

Per episode (first-alarm semantics: the supervisor's first engagement is its alarm):

- faulty episodes end ``detected`` (engaged at or after the first onset), ``premature``
  (engaged before it) or ``missed`` (never engaged); healthy ones ``false_alarm`` or
  ``correct`` (:func:`episode_outcome`). Rates are over their own population: the
  false-alarm rate over healthy episodes, detection, premature and missed rates over
  faulty ones;
- ``delay`` = engagement time - onset (detected only);
- ``isolation`` (isolator role, detected only): the final named joints ``correct``,
  ``wrong`` or ``undecided`` (:func:`isolation_outcome`); ``isolated`` = 1 if correct;
- ``bank_joint`` / ``bank_class`` (every role, on faulty episodes the kernel's alarm
  detected): the kernel isolation bank's decision, a joint and a joint x category
  (actuator, component, sensor), ``correct`` (it matches one of the episode's faults),
  ``wrong`` or ``undecided``;
- ``rmse`` = per-joint RMS of the true position error from the onset (healthy: from 0)
  to the episode end, from the kernel's 1 ms tracking error;
- ``score`` = 100 for a correct healthy episode, ``100 exp(-delay / 0.25 s)`` for a
  detected fault, 0 otherwise. The **composite score** is the mean episode score over
  healthy episodes and over faulty ones, averaged with equal weight (0-100, higher is
  better): it rewards fast detection and punishes false alarms and misses alike.
"""

from __future__ import annotations

import csv
import io
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from scara_fault.layout import ROLES, ObservationKind
from scara_fault.registry import (
    BASELINES,
    DEFAULT_FIXED_THRESHOLD,
    VECNORMALIZE_CHOICES,
    check_policy_spec,
    load_policy,
    policy_history,
    policy_label,
    policy_observation,
    unique_labels,
)
from scara_fault.rollout import (
    DELAY_SCALE,
    EpisodeMetrics,
    episode_outcome,
    episode_score,
    isolation_outcome,
    rollout_batch,
)
from scara_fault.suites import Suite, get_suite
from scara_fault.vector import MAX_ENVS, ScaraFaultVectorEnv, check_count

__all__ = [
    "DEFAULT_FIXED_THRESHOLD",
    "VECNORMALIZE_CHOICES",
    "check_policy_spec",
    "episode_score",
    "policy_label",
    "rollout_batch",
    "unique_labels",
    "EpisodeMetrics",
    "Summary",
    "evaluate",
    "load_policy",
    "run_benchmark",
    "kind_table",
    "paired_differences",
    "sensitivity",
    "sensitivity_table",
    "paired_table",
    "markdown_table",
    "episode_outcome",
    "isolation_outcome",
    "summarize",
    "BASELINES",
    "DELAY_SCALE",
]

ScoredRole = Literal["supervisor", "isolator"]
"""The roles the benchmark scores (the agent decides when to engage)."""


def evaluate(
    policy: Any,
    suite: str | Suite = "standard",
    *,
    role: ScoredRole | Literal["controller"] = "supervisor",
    num_envs: int = 128,
    num_threads: int | None = None,
    progress: Any = None,
    name: str | None = None,
    vecnormalize: str | None = None,
    history: int | None = None,
    peak_trace: list[tuple[np.ndarray, np.ndarray]] | None = None,
    observation: ObservationKind | None = None,
) -> list[EpisodeMetrics]:
    """Run every episode of ``suite`` with ``policy``; one :class:`EpisodeMetrics` each.

    ``progress`` is an optional callable ``progress(episodes_done)``; ``vecnormalize``
    is passed to :func:`load_policy`; ``history`` is the env's (for a policy trained on
    stacked observations; the baselines read the newest one and do not care): by
    default the one the policy file records (:func:`scara_fault.registry.policy_history`);
    ``observation`` likewise (:func:`scara_fault.registry.policy_observation`:
    ``"measurements"`` for an "RL alone" policy; the episodes are the same).
    ``peak_trace``, a list, gets each episode's ``(times, peaks)`` trace (supervisor role;
    :func:`scara_fault.rollout.rollout_batch`, :func:`tradeoff_from_traces`).

    ``role="controller"`` runs a controller agent: what it is measured on is the
    tracking (``rmse_q*``: from the onset in faulty episodes, the whole episode in
    healthy ones; ``episode_return``: the tracking reward; ``diverged``); the detection
    fields (``outcome``, ``score``, ...) then describe the kernel's own alarm, which
    starts the adaptive laws in that role, not the agent.
    """
    if role not in ROLES:
        raise ValueError(f"role = {role!r}: expected one of {list(ROLES)}")
    check_count(num_envs, "num_envs", MAX_ENVS)
    if history is None:
        history = policy_history(policy)
    if observation is None:
        observation = policy_observation(policy)
    s = get_suite(suite) if isinstance(suite, str) else suite
    # As few batches as num_envs allows, of equal size: no sub-env steps a padding
    # episode (432 episodes at num_envs = 128 are 4 batches of 108, not 3 x 128 + 48 + 80 idle).
    batches = -(-len(s.episodes) // int(num_envs))
    n = -(-len(s.episodes) // batches)
    env = ScaraFaultVectorEnv(
        num_envs=n,
        role=role,
        max_episode_steps=s.max_episode_steps,
        autoreset_mode="disabled",
        ground_truth=True,
        num_threads=num_threads,
        history=history,
        observation=observation,
        **s.env_kwargs,
    )
    pname, pol = load_policy(
        policy, role, env, s.id.removesuffix("-validation"), vecnormalize=vecnormalize, env_kwargs=s.env_kwargs
    )
    pname = name or pname
    out: list[EpisodeMetrics] = []
    try:
        for start in range(0, len(s.episodes), n):
            batch = s.episodes[start : start + n]
            results = rollout_batch(
                env,
                pol,
                pname,
                [e.seed for e in batch],
                [list(e.faults) for e in batch],
                s.max_episode_steps,
                peak_trace=peak_trace,
            )
            for i, (ep, r) in enumerate(zip(batch, results, strict=True)):
                out.append(EpisodeMetrics(pname, s.id, start + i, ep.seed, ep.label, **r))
            if progress is not None:
                progress(len(out))
    finally:
        env.close()
    return out


@dataclass
class Summary:
    """Aggregate metrics of one policy on one suite: ``{metric: (value, ci_low, ci_high)}``."""

    policy: str
    suite: str
    episodes: int
    metrics: dict[str, tuple[float, float, float]]


def _bootstrap(values: np.ndarray, stat: Callable[..., Any], rng: np.random.Generator, n: int) -> tuple:
    values = np.asarray(values, dtype=np.float64)
    values = values[~np.isnan(values)]
    if values.size == 0:
        return (float("nan"),) * 3
    point = stat(values)
    idx = rng.integers(0, values.size, size=(n, values.size))
    boots = stat(values[idx], axis=1)  # np.mean / np.median over each resample at once
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return float(point), float(lo), float(hi)


def summarize(metrics: Sequence[EpisodeMetrics], resamples: int = 2000, seed: int = 0) -> Summary:
    """Aggregate episodes of one policy on one suite, with 95 % bootstrap CIs."""
    if not metrics:
        raise ValueError("no episodes to summarize")
    rng = np.random.default_rng(seed)
    healthy = np.array([m.healthy for m in metrics])
    sensor = np.array([m.fault_class == "sensor" for m in metrics])
    outcome = np.array([m.outcome for m in metrics])
    faulty = ~healthy
    delay = np.array([m.delay for m in metrics])
    res: dict[str, tuple[float, float, float]] = {}

    def b(name: str, values: np.ndarray, stat: Callable[..., Any] = np.mean) -> None:
        res[name] = _bootstrap(values, stat, rng, resamples)

    b("detection_rate", (outcome[faulty] == "detected").astype(float))
    b("false_alarm_rate", (outcome[healthy] == "false_alarm").astype(float))
    b("premature_rate", (outcome[faulty] == "premature").astype(float))
    b("missed_rate", (outcome[faulty] == "missed").astype(float))
    for key in ("bank_joint", "bank_class", "isolation"):
        vals = np.array([getattr(m, key) for m in metrics])
        vals = vals[vals != ""]
        for what in ("correct", "wrong", "undecided"):
            b(f"{key}_{what}", (vals == what).astype(float))
    for cls, mask in (("sensor", sensor), ("nonsensor", ~sensor)):
        vals = np.array([m.bank_class for m in metrics])[mask]
        vals = vals[vals != ""]
        for what in ("correct", "wrong"):
            b(f"bank_class_{what}_{cls}", (vals == what).astype(float))
    acted = np.array([m.faults_acted for m in metrics])[faulty]
    hit = np.array([m.faults_detected for m in metrics])[faulty]
    res["per_fault_detection"] = _ratio_bootstrap(hit, acted, rng, resamples)
    b("inert_rate", np.array([m.inert for m in metrics])[healthy].astype(float))
    b("mean_delay", delay[faulty])
    b("median_delay", delay[faulty], np.median)
    b("isolation_accuracy", np.array([m.isolated for m in metrics]))
    for j in (1, 2, 3):
        b(f"rmse_q{j}", np.array([getattr(m, f"rmse_q{j}") for m in metrics if not m.healthy]))
    b("return", np.array([m.episode_return for m in metrics]))
    # Composites: equal weight to the healthy and the faulty class, resampled within each.
    for key in ("score", "iso_score", "score_v2"):
        values = np.array([getattr(m, key) for m in metrics])
        # score_v2 counts every drawn fault (from the nominal onset): its classes are the drawn ones.
        h = np.array([m.healthy and not m.inert for m in metrics]) if key == "score_v2" else healthy
        res[key] = _composite_bootstrap(values[h], values[~h], rng, resamples)
    return Summary(metrics[0].policy, metrics[0].suite, len(metrics), res)


def composite(healthy: np.ndarray, faulty: np.ndarray, healthy_weight: float = 0.5) -> float:
    """The composite score: ``healthy_weight`` times the mean healthy episode score plus
    the rest times the mean faulty one (a class without episodes drops out)."""
    if healthy.size and faulty.size:
        return float(healthy_weight * healthy.mean() + (1.0 - healthy_weight) * faulty.mean())
    return float(healthy.mean() if healthy.size else faulty.mean())


def _composite_bootstrap(
    sh: np.ndarray, sf: np.ndarray, rng: np.random.Generator, resamples: int
) -> tuple[float, float, float]:
    """The composite and its 95 % stratified bootstrap CI (each class resampled within itself)."""
    if not (sh.size or sf.size):
        return (float("nan"),) * 3
    ih = rng.integers(0, max(sh.size, 1), size=(resamples, sh.size))
    jf = rng.integers(0, max(sf.size, 1), size=(resamples, sf.size))
    boots_h = sh[ih].mean(axis=1) if sh.size else None
    boots_f = sf[jf].mean(axis=1) if sf.size else None
    if boots_h is not None and boots_f is not None:
        boots = 0.5 * (boots_h + boots_f)
    else:
        boots = boots_h if boots_h is not None else boots_f
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return composite(sh, sf), float(lo), float(hi)


def _ratio_bootstrap(
    num: np.ndarray, den: np.ndarray, rng: np.random.Generator, resamples: int
) -> tuple[float, float, float]:
    """``sum(num) / sum(den)`` over episodes with a 95 % bootstrap CI over episodes."""
    if den.sum() == 0:
        return (float("nan"),) * 3
    idx = rng.integers(0, den.size, size=(resamples, den.size))
    d = den[idx].sum(axis=1)
    boots = num[idx].sum(axis=1)[d > 0] / d[d > 0]
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return float(num.sum() / den.sum()), float(lo), float(hi)


_TABLE_METRICS = (
    ("score", "score", "{:.1f}"),
    ("iso_score", "isolation-aware score", "{:.1f}"),
    ("detection_rate", "detection (faulty)", "{:.3f}"),
    ("false_alarm_rate", "false alarm (healthy)", "{:.3f}"),
    ("premature_rate", "premature (faulty)", "{:.3f}"),
    ("missed_rate", "missed", "{:.3f}"),
    ("mean_delay", "mean delay (s)", "{:.3f}"),
    ("median_delay", "median delay (s)", "{:.3f}"),
    ("isolation_accuracy", "isolator correct", "{:.3f}"),
    ("bank_joint_correct", "bank joint correct", "{:.3f}"),
    ("bank_joint_wrong", "bank joint wrong", "{:.3f}"),
    ("bank_class_correct", "bank class correct", "{:.3f}"),
    ("bank_class_wrong", "bank class wrong", "{:.3f}"),
    ("bank_class_correct_nonsensor", "bank class correct (non-sensor)", "{:.3f}"),
    ("bank_class_wrong_nonsensor", "bank class wrong (non-sensor)", "{:.3f}"),
    ("bank_class_correct_sensor", "bank class correct (sensor)", "{:.3f}"),
    ("per_fault_detection", "per-fault detection", "{:.3f}"),
    ("inert_rate", "inert (share of healthy)", "{:.3f}"),
    ("score_v2", "score v2 (from onset)", "{:.1f}"),
    ("rmse_q1", "RMSE q1", "{:.2e}"),
    ("rmse_q2", "RMSE q2", "{:.2e}"),
    ("rmse_q3", "RMSE q3", "{:.2e}"),
    ("return", "return", "{:.1f}"),
)


#: The score settings the sensitivity table varies: the delay scale (s) and the healthy class's weight.
SENSITIVITY_SCALES = (0.1, 0.25, 1.0)
SENSITIVITY_WEIGHTS = (0.3, 0.5, 0.7)


def sensitivity(
    episodes: Sequence[EpisodeMetrics],
    scales: Sequence[float] = SENSITIVITY_SCALES,
    weights: Sequence[float] = SENSITIVITY_WEIGHTS,
) -> list[tuple[str, float, float, dict[str, float]]]:
    """``(suite, delay_scale, healthy_weight, {policy: composite})`` for every setting
    of the score's two free choices: how fast a detection's score decays with its delay
    and how much the healthy class weighs against the faulty one."""
    by: dict[str, dict[str, list[EpisodeMetrics]]] = {}
    for e in episodes:
        by.setdefault(e.suite, {}).setdefault(e.policy, []).append(e)
    out = []
    for suite, pols in by.items():
        for scale in scales:
            for w in weights:
                row = {}
                for pol, eps in pols.items():
                    scores = np.array([episode_score(e.healthy, e.outcome, e.delay, scale) for e in eps])
                    healthy = np.array([e.healthy for e in eps])
                    row[pol] = composite(scores[healthy], scores[~healthy], w)
                out.append((suite, float(scale), float(w), row))
    return out


def sensitivity_table(episodes: Sequence[EpisodeMetrics]) -> str:
    """:func:`sensitivity` as a Markdown table: each setting's composites and the
    policies' ranking, marked where it differs from the default setting's (0.25 s, 0.5)."""
    rows = sensitivity(episodes)
    if not rows:
        return ""
    lines = [
        "Sensitivity of the composite score to its free choices (delay scale, healthy weight):",
        "",
        "| suite | delay scale (s) | healthy weight | composite by policy | ranking | same ranking as default |",
        "|---|---|---|---|---|---|",
    ]
    default = {}
    for suite, scale, w, row in rows:
        if scale == DELAY_SCALE and w == 0.5:
            default[suite] = sorted(row, key=lambda p: -row[p])
    for suite, scale, w, row in rows:
        rank = sorted(row, key=lambda p: -row[p])
        vals = ", ".join(f"{p} {row[p]:.1f}" for p in row)
        same = "-" if suite not in default else ("yes" if rank == default[suite] else "**no**")
        lines.append(f"| {suite} | {scale:g} | {w:g} | {vals} | {' > '.join(rank)} | {same} |")
    return "\n".join(lines)


def _paired_draws(
    seed: int, resamples: int, nh: int, nf: int, cache: dict[tuple[int, int, int, int], tuple[np.ndarray, np.ndarray]]
) -> tuple[np.ndarray, np.ndarray]:
    """The resampled healthy and faulty indices of :func:`paired_differences`, drawn as
    they always were (healthy then faulty, resample by resample, from ``seed``): every
    policy of a suite gets the same ones, so they are drawn once per class sizes."""
    key = (seed, resamples, nh, nf)
    if key not in cache:
        rng = np.random.default_rng(seed)
        ih = np.empty((resamples, nh), dtype=np.int64)
        jf = np.empty((resamples, nf), dtype=np.int64)
        for r in range(resamples):
            if nh:
                ih[r] = rng.integers(0, nh, nh)
            if nf:
                jf[r] = rng.integers(0, nf, nf)
        cache[key] = (ih, jf)
    return cache[key]


def paired_differences(
    episodes: Sequence[EpisodeMetrics],
    reference: str = "analytic-adaptive",
    resamples: int = 2000,
    seed: int = 0,
) -> list[tuple[str, str, float, float, float]]:
    """``(suite, policy, difference, ci_low, ci_high)``: each policy's composite score
    minus ``reference``'s on the same episodes of a suite, with a 95 % paired
    bootstrap CI (the healthy and the faulty episodes resampled separately, as the
    composite weighs them, and the same resampled episodes for both policies: the
    episode-to-episode variation both share cancels)."""
    by: dict[tuple[str, str], dict[int, EpisodeMetrics]] = {}
    draws: dict[tuple[int, int, int, int], tuple[np.ndarray, np.ndarray]] = {}
    for e in episodes:
        by.setdefault((e.suite, e.policy), {})[e.index] = e
    out = []
    for (suite, pol), eps in by.items():
        ref = by.get((suite, reference))
        if pol == reference or ref is None or set(ref) != set(eps):
            continue
        idx = sorted(eps)
        healthy = np.array([eps[i].healthy for i in idx])
        d = np.array([eps[i].score - ref[i].score for i in idx])
        dh, df = d[healthy], d[~healthy]
        ih, jf = _paired_draws(seed, resamples, dh.size, df.size, draws)
        if dh.size and df.size:
            boots = 0.5 * dh[ih].mean(axis=1) + 0.5 * df[jf].mean(axis=1)
        else:
            boots = dh[ih].mean(axis=1) if dh.size else df[jf].mean(axis=1)
        lo, hi = np.percentile(boots, [2.5, 97.5])
        out.append((suite, pol, composite(dh, df), float(lo), float(hi)))
    return out


def paired_table(episodes: Sequence[EpisodeMetrics], reference: str = "analytic-adaptive") -> str:
    """:func:`paired_differences` as a Markdown table ("" without the reference)."""
    rows = paired_differences(episodes, reference)
    if not rows:
        return ""
    lines = [
        f"| suite | policy | score - {reference} (paired) [95 % CI] |",
        "|---|---|---|",
    ]
    lines += [f"| {s} | {p} | {d:+.2f} [{lo:+.2f}, {hi:+.2f}] |" for s, p, d, lo, hi in rows]
    return "\n".join(lines)


def kind_table(episodes: Sequence[EpisodeMetrics]) -> str:
    """Per suite, policy and (first) fault kind: episodes, detection rate and the
    kernel bank's isolation, joint and joint x category, as correct / wrong /
    undecided over the detected episodes (a Markdown table)."""
    groups: dict[tuple[str, str, str], list[EpisodeMetrics]] = {}
    for e in episodes:
        if not e.healthy:
            groups.setdefault((e.suite, e.policy, e.label), []).append(e)
    rows = [
        "| suite | policy | first fault kind | episodes | detected | bank joint correct / wrong / undecided "
        "| bank class correct / wrong / undecided |",
        "|---|---|---|---|---|---|---|",
    ]

    def frac(es: list[EpisodeMetrics], key: str) -> str:
        vals = [getattr(e, key) for e in es if getattr(e, key)]
        if not vals:
            return "-"
        return " / ".join(f"{sum(v == w for v in vals) / len(vals):.2f}" for w in ("correct", "wrong", "undecided"))

    for (suite, pol, label), es in sorted(groups.items()):
        det = np.mean([e.outcome == "detected" for e in es])
        iso = f"{frac(es, 'bank_joint')} | {frac(es, 'bank_class')}"
        rows.append(f"| {suite} | {pol} | {label} | {len(es)} | {det:.2f} | {iso} |")
    return "\n".join(rows)


def markdown_table(summaries: Sequence[Summary], with_ci: bool = True) -> str:
    """A Markdown table, one row per policy: value [95 % CI]."""
    head = "| suite | policy | " + " | ".join(label for _, label, _ in _TABLE_METRICS) + " |"
    rows = [head, "|" + "---|" * (len(_TABLE_METRICS) + 2)]
    for s in summaries:
        cells = []
        for key, _, fmt in _TABLE_METRICS:
            v, lo, hi = s.metrics[key]
            if np.isnan(v):
                cells.append("-")
            elif with_ci:
                cells.append(f"{fmt.format(v)} [{fmt.format(lo)}, {fmt.format(hi)}]")
            else:
                cells.append(fmt.format(v))
        rows.append(f"| {s.suite} | {s.policy} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def _csv_text(rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return buf.getvalue()


def tradeoff_curve(
    suite: str | Suite, thresholds: Sequence[float], role: ScoredRole = "supervisor", num_envs: int = 128
) -> list[tuple[float, float, float, float]]:
    """``(threshold, false_alarm_rate, mean_delay, detection_rate)`` of the fixed-threshold analytic FTC,
    one run of the suite per threshold (any role; for the supervisor role
    :func:`tradeoff_from_traces` gives the same numbers from one run of ``noftc``)."""
    out = []
    for thr in thresholds:
        s = summarize(evaluate(f"analytic-fixed:{thr}", suite, role=role, num_envs=num_envs), resamples=10)
        out.append(_curve_point(thr, s))
    return out


def _curve_point(thr: float, s: Summary) -> tuple[float, float, float, float]:
    m = s.metrics
    return float(thr), m["false_alarm_rate"][0], m["mean_delay"][0], m["detection_rate"][0]


def tradeoff_from_traces(
    episodes: Sequence[EpisodeMetrics],
    traces: Sequence[tuple[np.ndarray, np.ndarray]],
    thresholds: Sequence[float],
) -> list[tuple[float, float, float, float]]:
    """:func:`tradeoff_curve` (supervisor role) from one run of a policy that never
    engages (``evaluate("noftc", ..., peak_trace=traces)``): until a supervisor engages,
    its episode is bit for bit the one that never engages, so the fixed-threshold
    supervisor at ``thr`` engages at the first observation whose largest
    ``peak_residual`` exceeds ``thr``, and its outcome and delay follow from that time."""
    if len(episodes) != len(traces):
        raise ValueError(f"{len(episodes)} episodes but {len(traces)} traces")
    out = []
    for thr in thresholds:
        engaged = []
        for m, (times, peaks) in zip(episodes, traces, strict=True):
            hit = np.flatnonzero(peaks > thr)
            eng = float(times[hit[0]]) if hit.size else float("nan")
            o = episode_outcome(m.healthy, float("inf") if np.isnan(eng) else eng, m.activation)
            # Only the detection fields change; the rates come from summarize, as in
            # tradeoff_curve (the other fields stay noftc's and are not read here).
            delay = eng - m.activation if o == "detected" else np.nan
            engaged.append(replace(m, engage_time=eng, outcome=o, delay=delay))
        out.append(_curve_point(thr, summarize(engaged, resamples=10)))
    return out


def run_benchmark(
    policies: Sequence[Any] = BASELINES,
    suites: Sequence[str] = ("standard",),
    out: str | Path | None = None,
    *,
    role: ScoredRole = "supervisor",
    num_envs: int = 128,
    plots: bool = True,
    tradeoff_thresholds: Sequence[float] | None = (0.05, 0.08, 0.12, 0.16, 0.2, 0.25, 0.3, 0.4),
    progress: bool = False,
    vecnormalize: str | None = None,
) -> tuple[list[Summary], list[EpisodeMetrics]]:
    """Evaluate every policy on every suite; with ``out``, write ``episodes.csv``,
    ``summary.csv``, ``summary.md`` and the plots. Files appear only once everything
    has run: an interrupted run leaves no partial results in ``out``; the tables are
    written before the plots, so a failing plot cannot lose them. Everything that
    can be checked before the run is (policy labels, the output folder); without
    matplotlib a warning says so before the run and only the tables are written."""
    for s in suites:
        get_suite(s)
    check_count(num_envs, "num_envs", MAX_ENVS)
    unique_labels(policies)
    if out is not None:
        if not str(out).strip():
            raise ValueError(f"out = {out!r}: expected a folder path (not empty)")
        if Path(out).exists() and not Path(out).is_dir():
            raise ValueError(f"out = {str(out)!r} is a file; expected a folder")
        if plots:
            try:
                import matplotlib  # noqa: F401
            except ImportError:  # said before the run; the tables are written all the same
                import warnings

                warnings.warn(
                    "matplotlib is not installed: writing the tables only (pip install 'scara-fault[plot]' "
                    "for the plots, or pass --no-plots to silence this)",
                    stacklevel=2,
                )
                plots = False
    total = sum(len(get_suite(s).episodes) for s in suites) * len(policies)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="episode", desc="benchmark")
    summaries: list[Summary] = []
    episodes: list[EpisodeMetrics] = []
    # The trade-off curves (supervisor role: one per suite) from the traces of the one
    # run of "noftc" per suite: the benchmark's own if it has one, else one more run.
    # Other roles: one run per threshold, on the first suite only.
    curve_wanted = out is not None and plots and bool(tradeoff_thresholds)
    traced = curve_wanted and role == "supervisor"
    traces: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    noftc_eps: dict[str, list[EpisodeMetrics]] = {}
    try:
        for suite in suites:
            for policy in policies:
                done = [0]

                def tick(n: int, done: list[int] = done) -> None:
                    if bar is not None:
                        bar.update(n - done[0])
                    done[0] = n

                trace = traced and policy == "noftc" and suite not in noftc_eps
                eps = evaluate(
                    policy,
                    suite,
                    role=role,
                    num_envs=num_envs,
                    progress=tick,
                    vecnormalize=vecnormalize,
                    peak_trace=traces.setdefault(suite, []) if trace else None,
                )
                if trace:
                    noftc_eps[suite] = eps
                episodes.extend(eps)
                summaries.append(summarize(eps))
        for suite in suites if traced else ():
            if suite not in noftc_eps:
                traces[suite] = []
                noftc_eps[suite] = evaluate("noftc", suite, role=role, num_envs=num_envs, peak_trace=traces[suite])
    finally:
        if bar is not None:
            bar.close()
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".partial-", dir=out))
        try:
            names = [f.name for f in fields(EpisodeMetrics)]  # flat fields: no asdict deep copy
            (tmp / "episodes.csv").write_text(_csv_text([{k: getattr(e, k) for k in names} for e in episodes]))
            rows = []
            for summary in summaries:
                row: dict[str, Any] = {"suite": summary.suite, "policy": summary.policy, "episodes": summary.episodes}
                for k, (v, lo, hi) in summary.metrics.items():
                    row[k], row[k + "_ci_low"], row[k + "_ci_high"] = v, lo, hi
                rows.append(row)
            (tmp / "summary.csv").write_text(_csv_text(rows))
            parts = [
                markdown_table(summaries),
                paired_table(episodes, "analytic-adaptive"),
                paired_table(episodes, "analytic-calibrated"),
                kind_table(episodes),
                sensitivity_table(episodes),
            ]
            (tmp / "summary.md").write_text("\n\n".join(p for p in parts if p) + "\n")
            for f in tmp.iterdir():  # the tables land first: a failing plot cannot lose them
                os.replace(f, out / f.name)
            if plots:
                curves: dict[str, list[tuple[float, float, float, float]]] = {}
                if tradeoff_thresholds and traced:
                    curves = {
                        get_suite(s).id: tradeoff_from_traces(noftc_eps[s], traces[s], tradeoff_thresholds)
                        for s in suites
                    }
                elif tradeoff_thresholds:
                    first = get_suite(suites[0]).id
                    curves = {first: tradeoff_curve(suites[0], tradeoff_thresholds, role, num_envs)}
                from scara_fault.plots import benchmark_plots

                benchmark_plots(tmp, summaries, episodes, curves)
                for f in tmp.iterdir():
                    os.replace(f, out / f.name)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return summaries, episodes
