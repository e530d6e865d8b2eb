"""The benchmark's figures (``scores.png``, ``delays.png``, ``tradeoff.png``), kept apart
from the numbers: :mod:`scara_fault.benchmark` computes, this module draws. Needs the
``plot`` extra (matplotlib). Every figure states its population and counts, uses
seconds throughout and keeps its legend off the data."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from scara_fault.benchmark import Summary
    from scara_fault.rollout import EpisodeMetrics

__all__ = ["benchmark_plots"]


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def benchmark_plots(
    out: Path,
    summaries: Sequence[Summary],
    episodes: Sequence[EpisodeMetrics],
    curves: Mapping[str, Sequence[tuple[float, float, float, float]]] | None,
) -> list[Path]:
    """Write the figures into ``out``; returns their paths. ``curves``: per suite, the
    fixed-threshold analytic FTC's ``(threshold, false_alarm_rate, mean_delay,
    detection_rate)`` (:func:`scara_fault.benchmark.tradeoff_curve`)."""
    plt = _pyplot()
    suites = list(dict.fromkeys(s.suite for s in summaries))
    written = [_scores(plt, out, summaries, suites), _delays(plt, out, episodes, suites)]
    if curves:
        written.append(_tradeoff(plt, out, summaries, curves))
    return written


def _scores(plt: Any, out: Path, summaries: Sequence[Summary], suites: list[str]) -> Path:
    fig, axes = plt.subplots(1, len(suites), figsize=(4.6 * len(suites), 3.8), squeeze=False)
    for ax, suite in zip(axes[0], suites, strict=True):
        ss = [s for s in summaries if s.suite == suite]
        v = np.array([s.metrics["score"] for s in ss])
        ax.bar(range(len(ss)), v[:, 0], yerr=[v[:, 0] - v[:, 1], v[:, 2] - v[:, 0]], capsize=4, color="tab:blue")
        ax.set_xticks(range(len(ss)), [s.policy for s in ss], rotation=30, ha="right", fontsize=8)
        ax.set_ylim(0, 105)
        ax.set_ylabel("composite score (0-100)")
        ax.set_title(f"{suite} ({ss[0].episodes} episodes): mean score, 95 % bootstrap CI", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path = out / "scores.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _delays(plt: Any, out: Path, episodes: Sequence[EpisodeMetrics], suites: list[str]) -> Path:
    """Empirical CDF of the detection delay over the faulty episodes: the curve ends at
    the detection rate (missed and premature episodes never count as detected), and no
    delay is cut off (log time axis)."""
    fig, axes = plt.subplots(1, len(suites), figsize=(5.2 * len(suites), 3.9), squeeze=False)
    for ax, suite in zip(axes[0], suites, strict=True):
        eps = [e for e in episodes if e.suite == suite and not e.healthy]
        longest = max([e.delay for e in eps if e.outcome == "detected"], default=1.0)
        shortest = min([e.delay for e in eps if e.outcome == "detected" and e.delay > 0], default=1e-3)
        for pol in dict.fromkeys(e.policy for e in eps):
            mine = [e for e in eps if e.policy == pol]
            d = np.sort([max(e.delay, 1e-4) for e in mine if e.outcome == "detected"])
            if d.size == 0:
                continue
            frac = np.arange(1, d.size + 1) / len(mine)
            ax.step(d, frac, where="post", label=f"{pol} ({d.size}/{len(mine)} detected)")
        ax.set_xscale("log")
        ax.set_xlim(max(shortest / 2, 1e-4), longest * 1.5)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("detection delay (s, log scale)")
        ax.set_ylabel("fraction of faulty episodes detected")
        ax.set_title(f"{suite}: detection within a delay ({len(eps) // max(1, _npol(eps))} faulty)", fontsize=9)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.0, -0.18), ncol=2, frameon=False)
    fig.tight_layout()
    path = out / "delays.png"
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def _npol(eps: Sequence[EpisodeMetrics]) -> int:
    return len({e.policy for e in eps})


def _tradeoff(
    plt: Any, out: Path, summaries: Sequence[Summary], curves: Mapping[str, Sequence[tuple[float, float, float, float]]]
) -> Path:
    """One column per suite: detection rate (top) and mean detection delay (bottom)
    against the false-alarm rate, the fixed-threshold analytic FTC as a curve over its
    thresholds (labelled in rad/s), every policy a point with its 95 % CIs."""
    suites = list(curves)
    fig, axes = plt.subplots(2, len(suites), figsize=(4.4 * len(suites) + 1.8, 6.6), squeeze=False, sharex="col")
    markers = "*sDP^vXo"
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    policies = list(dict.fromkeys(s.policy for s in summaries))
    for col, suite in enumerate(suites):
        c = np.array(curves[suite], dtype=np.float64)
        ss = {s.policy: s for s in summaries if s.suite == suite}
        for k, (top, key, label) in enumerate(
            ((True, 3, "detection rate (faulty episodes)"), (False, 2, "mean detection delay (s)"))
        ):
            ax = axes[k, col]
            ax.plot(c[:, 1], c[:, key], "o-", color="grey", ms=4, label="analytic FTC, fixed threshold")
            placed: list[tuple[float, float]] = []
            span = (max(np.ptp(c[:, 1]), 1e-3), max(np.ptp(c[:, key]), 1e-3))
            for row in c:  # label a point only where it does not overprint another label
                fa, y = row[1], row[key]
                if np.isfinite(y) and all(
                    abs(fa - x) / span[0] > 0.08 or abs(y - v) / span[1] > 0.1 for x, v in placed
                ):
                    ax.annotate(
                        f"{row[0]:g}", (fa, y), textcoords="offset points", xytext=(4, 3), fontsize=6, color="dimgrey"
                    )
                    placed.append((fa, y))
            for i, pol in enumerate(policies):
                s = ss.get(pol)
                if s is None:
                    continue
                fa = s.metrics["false_alarm_rate"]
                y = s.metrics["detection_rate" if top else "mean_delay"]
                if not np.isfinite(y[0]):
                    continue  # never detects: no delay to draw
                ax.errorbar(
                    fa[0], y[0], xerr=[[fa[0] - fa[1]], [fa[2] - fa[0]]], yerr=[[y[0] - y[1]], [y[2] - y[0]]],
                    fmt=markers[i % len(markers)], color=colors[i % len(colors)], ms=7, capsize=2, lw=0.8, label=pol,
                )  # fmt: skip
            ax.set_ylabel(label, fontsize=8)
            ax.grid(alpha=0.3)
            if top:
                ax.set_ylim(-0.03, 1.03)
            else:
                ax.set_xlabel("false-alarm rate (healthy episodes)", fontsize=8)
        first = next(iter(ss.values()), None)
        title = f"{suite} ({first.episodes} episodes)" if first else suite
        axes[0, col].set_title(title, fontsize=9)
    seen: dict[str, Any] = {}
    for ax in axes.ravel():  # every policy once, whichever panel drew it
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            seen.setdefault(lab, h)
    labels = ["analytic FTC, fixed threshold", *(p for p in policies if p in seen)]
    handles = [seen[lab] for lab in labels if lab in seen]
    labels = [lab for lab in labels if lab in seen]
    fig.legend(handles, labels, fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 0.95), frameon=False,
               title="policies at their own operating point;\nCIs: 95 % bootstrap", title_fontsize=7)  # fmt: skip
    fig.suptitle("false alarms against detection, per suite (fixed-threshold labels: rad/s)", fontsize=10)
    fig.tight_layout()
    path = out / "tradeoff.png"
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path
