"""Episode rollouts and detection metrics shared by the demo, the tests and studies."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from scara_fault.env import decode_faults
from scara_fault.layout import obs_slice
from scara_fault.rollout import episode_outcome

__all__ = [
    "EpisodeResult",
    "run_episode",
    "threshold_comparison",
    "ThresholdComparison",
    "alarm_rates",
    "healthy_medians",
]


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
    alarm_ratio: np.ndarray = field(repr=False)
    times: np.ndarray = field(repr=False)
    trace: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    @property
    def detection_delay(self) -> float | None:
        """Engagement time minus onset, when the policy engaged after the onset."""
        if self.onset is None or self.engage_time is None or self.engage_time < self.onset:
            return None
        return self.engage_time - self.onset


def _event(t: Any) -> float | None:
    """An info event time (``+inf`` = has not happened) as this module's ``None``."""
    return float(t) if np.isfinite(t) else None


def _truth(env: gym.Env, info: dict[str, Any]) -> dict[str, Any]:
    """Every info key of the step ``info`` came from: ``info`` itself when the env puts
    them there (``ground_truth=True``), else the env's ``ground_truth()`` (the default
    info holds the reward terms only)."""
    base: Any = env.unwrapped
    return info if getattr(base, "ground_truth_in_info", True) else base.ground_truth()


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
    onset = _event(_truth(env, info)["fault_onset"])
    sq: list[np.ndarray] = []
    peaks: list[np.ndarray] = []
    ratios: list[np.ndarray] = []
    alarm_ratios: list[np.ndarray] = []
    times: list[float] = []
    rec: dict[str, list[np.ndarray]] = {k: [] for k in ("residual", "threshold", "position_error", "velocity_error")}
    total = 0.0
    steps = 0
    while True:
        action, _ = policy.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, info = env.step(action)
        info = _truth(env, info)
        total += float(reward)
        steps += 1
        t = info["time"]
        times.append(t)
        role = getattr(env.unwrapped, "role", "supervisor")
        if role != "controller":
            peaks.append(obs[obs_slice(role, "peak_residual")].copy())
            ratios.append(obs[obs_slice(role, "peak_ratio")].copy())
            fields = ("peak_ratio", "peak_torque_ratio", "peak_kinematic_ratio")
            alarm_ratios.append(np.max([obs[obs_slice(role, f)] for f in fields], axis=0))
        if onset is None or t >= onset:
            sq.append(np.asarray(info["position_error"]) ** 2)
        if record:
            for k in rec:
                rec[k].append(np.asarray(info[k]))
        if terminated or truncated:
            break
    rmse = np.sqrt(np.mean(sq, axis=0)) if sq else np.zeros(3)
    engage = _event(info["engage_time"])
    return EpisodeResult(
        onset=onset,
        alarm_time=_event(info["alarm_time"]),
        engage_time=engage,
        false_alarm=_outcome(onset, engage) in ("false_alarm", "premature"),
        rmse_post=rmse,
        episode_return=total,
        steps=steps,
        termination_reason="diverged" if info["diverged"] else None,
        fault_kinds=[f["kind"] for f in decode_faults(info["faults"])],
        peak_residual=np.asarray(peaks).reshape(-1, 3),
        peak_ratio=np.asarray(ratios).reshape(-1, 3),
        alarm_ratio=np.asarray(alarm_ratios).reshape(-1, 3),
        times=np.asarray(times),
        trace={k: np.asarray(v) for k, v in rec.items()} if record else {},
    )


@dataclass
class ThresholdComparison:
    """Adaptive vs fixed thresholds on the same episodes (no accommodation, so every
    detector sees the same residuals; first-alarm semantics).

    Each rate is over the population it is about: the **false-alarm rate** over healthy
    episodes (any alarm), the **premature-alarm rate** over faulty episodes (first alarm
    before the onset) and the **detection rate** over faulty episodes (first alarm at
    or after the onset). Detectors: the kernel's alarm (velocity, torque and kinematic
    residuals over their adaptive thresholds), the adaptive velocity threshold alone,
    and a fixed threshold on the velocity residual swept over ``fixed_grid`` (the
    matched one: the lowest false-alarm rate among those detecting at least as much as
    the adaptive velocity threshold, or else the highest detection rate).
    """

    episodes: int
    faulty: int
    healthy: int
    kernel_detection_rate: float
    kernel_false_alarm_rate: float
    kernel_premature_rate: float
    adaptive_detection_rate: float
    adaptive_false_alarm_rate: float
    adaptive_premature_rate: float
    fixed_grid: np.ndarray
    fixed_detection_rate: np.ndarray
    fixed_false_alarm_rate: np.ndarray
    fixed_premature_rate: np.ndarray
    matched_fixed_threshold: float
    matched_false_alarm_rate: float
    matched_premature_rate: float
    matched_detection_rate: float
    matched_reaches: bool
    kinds: list[str | None] = field(default_factory=list, repr=False)
    kernel_detected: list[bool] = field(default_factory=list, repr=False)
    adaptive_detected: list[bool] = field(default_factory=list, repr=False)

    def detection_by_kind(self) -> dict[str, tuple[float, float, int]]:
        """Detection rate of the kernel's alarm and of the adaptive velocity threshold
        alone, and the episode count, per (first) fault kind."""
        out: dict[str, list[tuple[bool, bool]]] = {}
        for kind, k, a in zip(self.kinds, self.kernel_detected, self.adaptive_detected, strict=True):
            if kind is not None:
                out.setdefault(kind, []).append((k, a))
        return {
            kind: (float(np.mean([k for k, _ in v])), float(np.mean([a for _, a in v])), len(v))
            for kind, v in sorted(out.items())
        }

    def kind_table(self) -> str:
        """A Markdown table of :meth:`detection_by_kind`."""
        rows = [
            "| first fault kind | episodes | kernel alarm (all residuals) | adaptive velocity threshold alone |",
            "|---|---|---|---|",
        ]
        rows += [f"| {k} | {n} | {kr:.2f} | {ar:.2f} |" for k, (kr, ar, n) in self.detection_by_kind().items()]
        return "\n".join(rows)

    @property
    def adaptive_dominates(self) -> bool:
        """True when the matched fixed threshold either raises more alarms where it
        should not (healthy or premature) or cannot reach the adaptive detection rate."""
        worse_alarms = (
            self.matched_false_alarm_rate > self.adaptive_false_alarm_rate
            or self.matched_premature_rate > self.adaptive_premature_rate
        )
        return (not self.matched_reaches) or worse_alarms

    def table(self) -> str:
        """A Markdown table of the comparison."""
        rows = [
            f"| detector ({self.healthy} healthy, {self.faulty} faulty episodes) | detection rate (faulty) "
            "| false-alarm rate (healthy) | premature-alarm rate (faulty) |",
            "|---|---|---|---|",
            f"| kernel alarm: velocity, torque and kinematic residuals, adaptive thresholds "
            f"| {self.kernel_detection_rate:.3f} | {self.kernel_false_alarm_rate:.3f} "
            f"| {self.kernel_premature_rate:.3f} |",
            f"| adaptive velocity threshold alone | {self.adaptive_detection_rate:.3f} "
            f"| {self.adaptive_false_alarm_rate:.3f} | {self.adaptive_premature_rate:.3f} |",
        ]
        label = (
            "fixed velocity threshold, lowest false alarms at >= the adaptive velocity detection rate"
            if self.matched_reaches
            else "fixed velocity threshold with the highest detection rate (none reaches the adaptive one)"
        )
        rows.append(
            f"| {label}: {self.matched_fixed_threshold:.4g} rad/s "
            f"| {self.matched_detection_rate:.3f} | {self.matched_false_alarm_rate:.3f} "
            f"| {self.matched_premature_rate:.3f} |"
        )
        return "\n".join(rows)


def _outcome(onset: float | None, alarm: float | None) -> str:
    """:func:`scara_fault.rollout.episode_outcome` for this module's None-for-never times."""
    inf = float("inf")
    return episode_outcome(onset is None, inf if alarm is None else alarm, inf if onset is None else onset)


def _first_alarm(flags: np.ndarray, times: np.ndarray) -> float | None:
    idx = np.flatnonzero(flags)
    return float(times[idx[0]]) if idx.size else None


def alarm_rates(first: list[float | None], onsets: list[float | None]) -> tuple[float, float, float]:
    """``(detection over faulty, false alarm over healthy, premature over faulty)`` of
    first-alarm times against onsets (None: no alarm / healthy)."""
    outcomes = [_outcome(o, a) for a, o in zip(first, onsets, strict=True)]
    n_healthy = max(sum(o is None for o in onsets), 1)
    n_faulty = max(sum(o is not None for o in onsets), 1)
    fa = outcomes.count("false_alarm") / n_healthy
    return outcomes.count("detected") / n_faulty, fa, outcomes.count("premature") / n_faulty


def threshold_comparison(
    episodes: int = 200,
    seed: int = 10_000,
    fixed_grid: np.ndarray | None = None,
    **env_kwargs: Any,
) -> ThresholdComparison:
    """Run ``episodes`` randomised episodes with no accommodation and compare the
    kernel's alarm, the adaptive velocity threshold alone and every fixed threshold of
    ``fixed_grid`` (one value for all joints) on exactly the same residuals (peaks over
    each 10 ms step, at 1 ms)."""
    from scara_fault.policies import NoFTC

    if episodes < 1:
        raise ValueError(f"episodes = {episodes} must be >= 1")
    grid = np.geomspace(0.005, 1.0, 60) if fixed_grid is None else np.asarray(fixed_grid, dtype=np.float64)
    kwargs = {"preset": "randomized", **env_kwargs, "role": "supervisor"}
    env = gym.make("ScaraFault-v0", **kwargs)
    policy = NoFTC(env)
    first_kernel: list[float | None] = []
    first_adaptive: list[float | None] = []
    peak_series: list[tuple[np.ndarray, np.ndarray]] = []
    onsets: list[float | None] = []
    kinds: list[str | None] = []
    for i in range(episodes):
        r = run_episode(env, policy, seed=seed + i)
        onsets.append(r.onset)
        kinds.append(r.fault_kinds[0] if r.fault_kinds else None)
        first_kernel.append(_first_alarm(np.any(r.alarm_ratio > 1.0, axis=1), r.times))
        first_adaptive.append(_first_alarm(np.any(r.peak_ratio > 1.0, axis=1), r.times))
        peak_series.append((np.max(r.peak_residual, axis=1), r.times))
    env.close()

    kd, kfa, kpre = alarm_rates(first_kernel, onsets)
    ad, afa, apre = alarm_rates(first_adaptive, onsets)
    fdr = np.empty(grid.size)
    ffa = np.empty(grid.size)
    fpre = np.empty(grid.size)
    for k, c in enumerate(grid):
        fdr[k], ffa[k], fpre[k] = alarm_rates([_first_alarm(p > c, t) for p, t in peak_series], onsets)
    ok = np.flatnonzero(fdr >= ad)
    reaches = bool(ok.size)
    if reaches:
        best = int(ok[np.lexsort((fpre[ok], ffa[ok]))[0]])
    else:
        top = np.flatnonzero(fdr == fdr.max())
        best = int(top[np.argmin(ffa[top])])

    def detected(first: list[float | None]) -> list[bool]:
        return [a is not None and o is not None and a >= o for a, o in zip(first, onsets, strict=True)]

    return ThresholdComparison(
        episodes=episodes,
        faulty=sum(o is not None for o in onsets),
        healthy=sum(o is None for o in onsets),
        kernel_detection_rate=kd,
        kernel_false_alarm_rate=kfa,
        kernel_premature_rate=kpre,
        adaptive_detection_rate=ad,
        adaptive_false_alarm_rate=afa,
        adaptive_premature_rate=apre,
        fixed_grid=grid,
        fixed_detection_rate=fdr,
        fixed_false_alarm_rate=ffa,
        fixed_premature_rate=fpre,
        matched_fixed_threshold=float(grid[best]),
        matched_false_alarm_rate=float(ffa[best]),
        matched_premature_rate=float(fpre[best]),
        matched_detection_rate=float(fdr[best]),
        matched_reaches=reaches,
        kinds=kinds,
        kernel_detected=detected(first_kernel),
        adaptive_detected=detected(first_adaptive),
    )


def healthy_medians(env_kwargs: dict[str, Any], seeds: Any, steps: int = 500) -> dict[str, np.ndarray]:
    """Medians per joint over healthy episodes (forced fault-free, never engaging) of
    ``env_kwargs`` with the reset seeds ``seeds``: the torque threshold (``torque``),
    the diagonal coupling bound ``Ē_jj`` (``e_diag``, every 10th step), the kinematic
    threshold (``kinematic``), ``|q'|`` (``speed``) and ``|tau|`` (``tau``), what the
    guaranteed-detectable fault sizes are computed from (``scripts/guaranteed_sizes.py``,
    ``experiments/claims.py``)."""
    env = gym.make("ScaraFault-v0", **{**env_kwargs, "ground_truth": True})
    base: Any = env.unwrapped  # the ScaraFaultEnv, whose kernel reports the coupling bound
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ("torque", "e_diag", "kinematic", "speed", "tau")}
    for seed in seeds:
        env.reset(seed=int(seed), options={"faults": []})
        for k in range(steps):
            obs, _, term, trunc, info = env.step(0)
            rows["torque"].append(obs[obs_slice("supervisor", "torque_threshold")])
            rows["kinematic"].append(obs[obs_slice("supervisor", "kinematic_threshold")])
            rows["speed"].append(np.abs(info["qd"]))
            rows["tau"].append(np.abs(info["torque"]))
            if k % 10 == 0:
                rows["e_diag"].append(np.diag(np.asarray(base._core.coupling_bound())))
            if term or trunc:
                break
    env.close()
    return {k: np.median(np.asarray(v), axis=0) for k, v in rows.items()}
