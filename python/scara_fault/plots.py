"""The benchmark's figures (``scores.png``, ``delays.png``, ``tradeoff.png``), kept apart
from the numbers: :mod:`scara_fault.benchmark` computes, this module draws. Needs the
``plot`` extra (matplotlib). Every figure states its population and counts, uses
seconds throughout and keeps its legend off the data."""

from __future__ import annotations

from collections.abc import Sequence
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
    curve: Sequence[tuple[float, float, float]] | None,
) -> list[Path]:
    """Write the figures into ``out``; returns their paths."""
    plt = _pyplot()
    suites = list(dict.fromkeys(s.suite for s in summaries))
    written = [_scores(plt, out, summaries, suites), _delays(plt, out, episodes, suites)]
    if curve:
        written.append(_tradeoff(plt, out, summaries, curve, suites[0]))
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
    plt: Any, out: Path, summaries: Sequence[Summary], curve: Sequence[tuple[float, float, float]], suite: str
) -> Path:
    fig, ax = plt.subplots(figsize=(6.8, 4.0))
    c = np.array(curve, dtype=np.float64)
    ax.plot(c[:, 1], c[:, 2], "o-", color="grey", label="analytic FTC, fixed threshold (labels: rad/s)")
    placed: list[tuple[float, float]] = []
    span = (max(np.ptp(c[:, 1]), 1e-9), max(np.ptp(c[:, 2]), 1e-9))
    for thr, fa, dl in curve:  # label a point only where it does not overprint another label
        if all(abs(fa - x) / span[0] > 0.06 or abs(dl - y) / span[1] > 0.08 for x, y in placed):
            ax.annotate(f"{thr:g}", (fa, dl), textcoords="offset points", xytext=(4, 4), fontsize=7, color="dimgrey")
            placed.append((fa, dl))
    never = []
    for s in summaries:
        if s.suite != suite:
            continue
        fa, dl = s.metrics["false_alarm_rate"][0], s.metrics["mean_delay"][0]
        if np.isfinite(dl):
            ax.plot(fa, dl, "*", ms=11, label=s.policy)
        else:
            never.append(s.policy)
    ax.set_xlabel("false-alarm rate (healthy episodes)")
    ax.set_ylabel("mean detection delay (s)")
    ax.set_title(f"{suite}: false alarms vs detection delay", fontsize=9)
    ax.grid(alpha=0.3)
    note = f"not drawn (never detects, no delay): {', '.join(never)}" if never else None
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False, title=note, title_fontsize=6)
    fig.tight_layout()
    path = out / "tradeoff.png"
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path
