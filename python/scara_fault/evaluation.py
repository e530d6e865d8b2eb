"""Episode rollouts and detection metrics shared by the demo, the tests and studies."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["EpisodeResult", "run_episode", "threshold_comparison", "ThresholdComparison"]


@dataclass
class EpisodeResult:
    """What one episode showed.

    ``rmse_post`` is the per-joint RMS of the true position error from the first fault
    onset to the end of the episode (the whole episode when healthy), sampled at the
    env step; ``trace`` holds per-step arrays when ``record=True``.
    """

    onset: float | None
    alarm_time: float | None
    engage_time: float | None
    false_alarm: bool
    rmse_post: np.ndarray
    episode_return: float
    steps: int
    termination_reason: str | None
    fault_kinds: list[str]
    peak_residual: np.ndarray = field(repr=False)
    peak_ratio: np.ndarray = field(repr=False)
    times: np.ndarray = field(repr=False)
    trace: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    @property
    def detection_delay(self) -> float | None:
        """Engagement time minus onset, when the policy engaged after the onset."""
        if self.onset is None or self.engage_time is None or self.engage_time < self.onset:
            return None
        return self.engage_time - self.onset


def run_episode(
    env: gym.Env,
    policy: Any,
    *,
    seed: int | None = None,
    options: dict[str, Any] | None = None,
    record: bool = False,
) -> EpisodeResult:
    """Roll out one episode of ``policy`` (anything with SB3-style ``predict``)."""
    obs, info = env.reset(seed=seed, options=options)
    onset = info["fault_onset"]
    sq: list[np.ndarray] = []
    peaks: list[np.ndarray] = []
    ratios: list[np.ndarray] = []
    times: list[float] = []
    rec: dict[str, list[np.ndarray]] = {k: [] for k in ("residual", "threshold", "position_error", "velocity_error")}
    total = 0.0
    steps = 0
    while True:
        action, _ = policy.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        steps += 1
        t = info["time"]
        times.append(t)
        if obs.shape[0] >= 18 and env.unwrapped.role == "supervisor":
            peaks.append(obs[12:15].copy())
            ratios.append(obs[15:18].copy())
        if onset is None or t >= onset:
            sq.append(np.asarray(info["position_error"]) ** 2)
        if record:
            for k in rec:
                rec[k].append(np.asarray(info[k]))
        if terminated or truncated:
            break
    rmse = np.sqrt(np.mean(sq, axis=0)) if sq else np.zeros(3)
    return EpisodeResult(
        onset=onset,
        alarm_time=info["alarm_time"],
        engage_time=info["engage_time"],
        false_alarm=bool(info["engage_time"] is not None and (onset is None or info["engage_time"] < onset)),
        rmse_post=rmse,
        episode_return=total,
        steps=steps,
        termination_reason=info["termination_reason"],
        fault_kinds=[f["kind"] for f in info["faults"]],
        peak_residual=np.asarray(peaks).reshape(-1, 3),
        peak_ratio=np.asarray(ratios).reshape(-1, 3),
        times=np.asarray(times),
        trace={k: np.asarray(v) for k, v in rec.items()} if record else {},
    )


@dataclass
class ThresholdComparison:
    """Adaptive vs fixed threshold on the same episodes (first-alarm semantics).

    A false alarm is a first alarm before the onset (any alarm in a healthy
    episode), counted over all episodes; a detection is a first alarm at or after the
    onset, counted over faulty episodes.
    """

    episodes: int
    faulty: int
    adaptive_detection_rate: float
    adaptive_false_alarm_rate: float
    fixed_grid: np.ndarray
    fixed_detection_rate: np.ndarray
    fixed_false_alarm_rate: np.ndarray
    matched_fixed_threshold: float
    matched_false_alarm_rate: float
    matched_detection_rate: float
    matched_reaches: bool
    kinds: list[str | None] = field(default_factory=list, repr=False)
    adaptive_detected: list[bool] = field(default_factory=list, repr=False)

    def detection_by_kind(self) -> dict[str, tuple[float, int]]:
        """Adaptive-threshold detection rate and episode count per (first) fault kind."""
        out: dict[str, list[bool]] = {}
        for kind, hit in zip(self.kinds, self.adaptive_detected, strict=True):
            if kind is not None:
                out.setdefault(kind, []).append(hit)
        return {k: (float(np.mean(v)), len(v)) for k, v in sorted(out.items())}

    def kind_table(self) -> str:
        """A Markdown table of :meth:`detection_by_kind`."""
        rows = ["| first fault kind | episodes | adaptive detection rate |", "|---|---|---|"]
        rows += [f"| {k} | {n} | {rate:.2f} |" for k, (rate, n) in self.detection_by_kind().items()]
        return "\n".join(rows)

    @property
    def adaptive_dominates(self) -> bool:
        """True when the matched fixed threshold raises more false alarms (and, if it
        cannot reach the adaptive detection rate, also detects less)."""
        return self.matched_false_alarm_rate > self.adaptive_false_alarm_rate and (
            self.matched_reaches or self.matched_detection_rate < self.adaptive_detection_rate
        )

    def table(self) -> str:
        """A Markdown table of the comparison."""
        rows = [
            f"| detector ({self.episodes} episodes, {self.faulty} faulty) | detection rate | false-alarm rate |",
            "|---|---|---|",
            f"| adaptive threshold | {self.adaptive_detection_rate:.3f} | {self.adaptive_false_alarm_rate:.3f} |",
        ]
        label = (
            "best fixed threshold at >= the adaptive detection rate"
            if self.matched_reaches
            else "fixed threshold with the highest detection rate (none reaches the adaptive one)"
        )
        rows.append(
            f"| {label}: {self.matched_fixed_threshold:.4g} rad/s "
            f"| {self.matched_detection_rate:.3f} | {self.matched_false_alarm_rate:.3f} |"
        )
        return "\n".join(rows)


def _first_alarm(flags: np.ndarray, times: np.ndarray) -> float | None:
    idx = np.flatnonzero(flags)
    return float(times[idx[0]]) if idx.size else None


def threshold_comparison(
    episodes: int = 200,
    seed: int = 10_000,
    fixed_grid: np.ndarray | None = None,
    **env_kwargs: Any,
) -> ThresholdComparison:
    """Run ``episodes`` randomised episodes with no accommodation and compare the
    adaptive threshold with every fixed threshold of ``fixed_grid`` (one value for all
    joints) on exactly the same residuals (peaks over each 10 ms step, at 1 ms)."""
    from scara_fault.policies import NoFTC

    if episodes < 1:
        raise ValueError(f"episodes = {episodes} must be >= 1")
    grid = np.geomspace(0.005, 1.0, 60) if fixed_grid is None else np.asarray(fixed_grid, dtype=np.float64)
    kwargs = {"preset": "randomized", **env_kwargs, "role": "supervisor"}
    env = gym.make("ScaraFault-v0", **kwargs)
    policy = NoFTC(env)
    first_adaptive: list[float | None] = []
    peak_series: list[tuple[np.ndarray, np.ndarray]] = []
    onsets: list[float | None] = []
    kinds: list[str | None] = []
    for i in range(episodes):
        r = run_episode(env, policy, seed=seed + i)
        onsets.append(r.onset)
        kinds.append(r.fault_kinds[0] if r.fault_kinds else None)
        first_adaptive.append(_first_alarm(np.any(r.peak_ratio > 1.0, axis=1), r.times))
        peak_series.append((np.max(r.peak_residual, axis=1), r.times))
    env.close()

    def rates(first: list[float | None]) -> tuple[float, float]:
        fa = sum(1 for a, o in zip(first, onsets, strict=True) if a is not None and (o is None or a < o))
        faulty = [(a, o) for a, o in zip(first, onsets, strict=True) if o is not None]
        det = sum(1 for a, o in faulty if a is not None and a >= o)
        return det / max(len(faulty), 1), fa / episodes

    ad, afa = rates(first_adaptive)
    fdr = np.empty(grid.size)
    ffa = np.empty(grid.size)
    for k, c in enumerate(grid):
        fdr[k], ffa[k] = rates([_first_alarm(p > c, t) for p, t in peak_series])
    ok = np.flatnonzero(fdr >= ad)
    reaches = bool(ok.size)
    if reaches:
        best = int(ok[np.argmin(ffa[ok])])
    else:
        top = np.flatnonzero(fdr == fdr.max())
        best = int(top[np.argmin(ffa[top])])
    matched = (float(grid[best]), float(ffa[best]), float(fdr[best]))
    return ThresholdComparison(
        episodes=episodes,
        faulty=sum(o is not None for o in onsets),
        adaptive_detection_rate=ad,
        adaptive_false_alarm_rate=afa,
        fixed_grid=grid,
        fixed_detection_rate=fdr,
        fixed_false_alarm_rate=ffa,
        matched_fixed_threshold=matched[0],
        matched_false_alarm_rate=matched[1],
        matched_detection_rate=matched[2],
        matched_reaches=reaches,
        kinds=kinds,
        adaptive_detected=[
            a is not None and o is not None and a >= o for a, o in zip(first_adaptive, onsets, strict=True)
        ],
    )
