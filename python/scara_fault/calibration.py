"""The calibrated classical baseline: the analytic FTC's residuals with thresholds fitted
to a plant distribution instead of bounded over the whole uncertainty box.

The guaranteed thresholds (``analytic-adaptive``) hold for every plant in the box, so on
a suite's plant distribution they are conservative: the largest healthy
residual/threshold ratio is well below 1. The calibrated rule keeps the residuals and
their thresholds and rescales each family (velocity, torque, kinematic) and joint by
a constant ``c[f, j]``: engage when the last step's peak ratio of family ``f`` on joint
``j`` exceeds ``c[f, j]``. The constants come from healthy data of a suite's
**validation** split only (never its test episodes):

1. Roll the validation episodes out without accommodation (until a supervisor engages,
   its episode is the never-engaging one, so the rule's first engagement follows from
   these traces exactly).
2. The *shape* ``s[f, j]``: the largest peak ratio per channel over the faulty
   episodes' steps before their first onset (healthy operation of every plant and
   reference the suite draws).
3. The *level* ``lam``: each healthy validation episode's statistic
   ``S_i = max_{f, j} peak_i[f, j] / s[f, j]`` (its largest ratio over the whole
   episode); ``lam`` is the ``k``-th smallest of the ``n`` values with
   ``k = ceil((n + 1)(1 - target))`` (at most ``n``). By exchangeability of healthy
   episodes (split conformal prediction) a new healthy episode of the same env then
   raises an alarm with probability at most ``1 - k / (n + 1)``: the **promised rate**.
4. ``c = margin * lam * s`` (``margin`` >= 1 only lowers the rate further).

What it promises is a false-alarm *rate on the distribution it was calibrated on*
(marginal over calibration sets), not the worst-case bound of the guaranteed
thresholds: a plant outside that distribution (the ``mismatch`` suite) can break it.
``scara-fault calibrate --suite NAME`` recalibrates; the shipped calibrations live in
``scara_fault/calibrations/`` (one JSON file per suite, with the env configuration they
were fitted in, which is what selects them).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np

from scara_fault.layout import obs_slice
from scara_fault.suites import Suite, get_suite

__all__ = [
    "CALIBRATION_FORMAT",
    "FAMILIES",
    "Calibration",
    "calibrate",
    "find_calibration",
    "load_calibration",
    "packaged_calibrations",
    "peak_traces",
]

#: The residual families a calibration rescales, as observation fields (rows of ``constants``).
FAMILIES = ("peak_ratio", "peak_torque_ratio", "peak_kinematic_ratio")
#: Version of the calibration file format.
CALIBRATION_FORMAT = 1
#: Smallest shape a channel gets (a channel whose healthy ratio stays near 0 would
#: otherwise alarm on noise-free rounding).
MIN_SHAPE = 0.05


@dataclass(frozen=True)
class Calibration:
    """Calibrated per-family, per-joint thresholds on the peak ratios (rows
    :data:`FAMILIES`, columns q1..q3) and how they were obtained."""

    suite: str
    env_kwargs: dict[str, Any]
    constants: tuple[tuple[float, float, float], ...]
    target: float
    margin: float
    promised_rate: float
    healthy_episodes: int
    shape_windows: int
    format: int = CALIBRATION_FORMAT

    @property
    def array(self) -> np.ndarray:
        """The constants as a ``(3, 3)`` array."""
        return np.asarray(self.constants, dtype=np.float64)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, sort_keys=True) + "\n"


def peak_traces(suite: str | Suite, num_envs: int = 128) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each episode of ``suite`` rolled out without accommodation: ``(times, peaks)``,
    the time of every observation and its peak ratios, shape ``(steps, 3, 3)`` (rows
    :data:`FAMILIES`), in episode order."""
    from scara_fault.rollout import _start
    from scara_fault.vector import ScaraFaultVectorEnv

    s = get_suite(suite) if isinstance(suite, str) else suite
    batches = -(-len(s.episodes) // int(num_envs))
    n = -(-len(s.episodes) // batches)
    env = ScaraFaultVectorEnv(
        num_envs=n,
        max_episode_steps=s.max_episode_steps,
        autoreset_mode="disabled",
        ground_truth=True,
        **s.env_kwargs,
    )
    cols = [obs_slice("supervisor", f) for f in FAMILIES]
    out: list[tuple[np.ndarray, np.ndarray]] = []
    try:
        for start in range(0, len(s.episodes), n):
            batch = s.episodes[start : start + n]
            _start(env, [e.seed for e in batch], [list(e.faults) for e in batch], None, False)
            times, peaks = [], []
            alive = np.ones(n, dtype=bool)
            action = np.zeros(n, dtype=np.int64)
            for _ in range(s.max_episode_steps):
                obs, _, term, trunc, info = env.step(action)
                times.append(np.asarray(info["time"], dtype=np.float64))
                peaks.append(np.stack([obs[:, c] for c in cols], axis=1))
                alive &= ~(term | trunc)
                if not alive.any():
                    break
            tt, pp = np.array(times), np.array(peaks)
            for i in range(len(batch)):
                out.append((tt[:, i], pp[:, i]))
    finally:
        env.close()
    return out


def _window_max(times: np.ndarray, peaks: np.ndarray, until: float) -> np.ndarray | None:
    """The largest peak ratio per channel over the observations at or before ``until``."""
    keep = times <= until
    if not keep.any():
        return None
    return peaks[keep].max(axis=0)


def calibrate(
    suite: str | Suite,
    *,
    target: float = 0.0,
    margin: float = 1.1,
    num_envs: int = 128,
    traces: list[tuple[np.ndarray, np.ndarray]] | None = None,
) -> Calibration:
    """Calibrate on ``suite``'s **validation** split (a suite name or id; a
    :class:`Suite` is used as given, so pass its validation split yourself).
    ``target``: the false-alarm rate per healthy episode to promise (0: the most
    conservative order statistic, the largest healthy value, which promises
    ``1 / (n + 1)``); ``margin`` multiplies the result. ``traces``: precomputed
    :func:`peak_traces` of that split."""
    if not (isinstance(target, (int, float)) and 0.0 <= target < 1.0):
        raise ValueError(f"target = {target!r} is out of range: must be in [0, 1)")
    if not (isinstance(margin, (int, float)) and 1.0 <= margin <= 10.0):
        raise ValueError(f"margin = {margin!r} is out of range: must be in [1, 10]")
    s = get_suite(suite, split="validation") if isinstance(suite, str) else suite
    if traces is None:
        traces = peak_traces(s, num_envs=num_envs)
    if len(traces) != len(s.episodes):
        raise ValueError(f"{len(traces)} traces for {len(s.episodes)} episodes of {s.id}")
    shape_w = []
    healthy_w = []
    for ep, (tt, pp) in zip(s.episodes, traces, strict=True):
        if ep.healthy:
            healthy_w.append(pp.max(axis=0))
        else:
            w = _window_max(tt, pp, min(f["onset"] for f in ep.faults))
            if w is not None:
                shape_w.append(w)
    if not healthy_w or not shape_w:
        raise ValueError(f"{s.id} has no healthy episodes or no pre-onset steps to calibrate on")
    shape = np.maximum(np.max(shape_w, axis=0), MIN_SHAPE)
    stats = np.sort([float(np.max(w / shape)) for w in healthy_w])
    n = stats.size
    k = min(n, max(1, math.ceil((n + 1) * (1.0 - target))))
    lam = max(float(stats[k - 1]), 1.0)  # never below the shape itself
    constants = margin * lam * shape
    return Calibration(
        suite=s.id.removesuffix("-validation"),
        env_kwargs=dict(s.env_kwargs),
        constants=tuple((float(r[0]), float(r[1]), float(r[2])) for r in constants),
        target=float(target),
        margin=float(margin),
        promised_rate=1.0 - k / (n + 1),
        healthy_episodes=n,
        shape_windows=len(shape_w),
    )


def load_calibration(path: str | Path) -> Calibration:
    """A calibration file written by :func:`calibrate` (``scara-fault calibrate``)."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot read calibration file {str(path)!r}: {exc}") from None
    if not isinstance(raw, dict) or raw.get("format") != CALIBRATION_FORMAT:
        raise ValueError(f"{path}: not a calibration file of format {CALIBRATION_FORMAT}")
    try:
        raw["constants"] = tuple(tuple(float(x) for x in row) for row in raw["constants"])  # JSON lists
        cal = Calibration(**raw)
        c = cal.array
    except (TypeError, ValueError, KeyError) as exc:
        raise ValueError(f"{path}: malformed calibration ({exc})") from None
    if c.shape != (3, 3) or not np.all(np.isfinite(c)) or np.any(c <= 0):
        raise ValueError(f"{path}: constants must be a 3 x 3 array of finite positive numbers")
    return cal


def _version_key(suite_id: str) -> tuple[str, int]:
    base, _, ver = suite_id.partition("-v")
    return base, int(ver) if ver.isdigit() else 0


def packaged_calibrations() -> dict[str, Path]:
    """The calibrations shipped in the package, by suite id."""
    root = files("scara_fault") / "calibrations"
    return {p.name.removesuffix(".json"): Path(str(p)) for p in root.iterdir() if p.name.endswith(".json")}


def find_calibration(env_kwargs: dict[str, Any], suite: str | None = None) -> Calibration:
    """The packaged calibration fitted in the env configuration ``env_kwargs`` (a
    calibration is valid for the plant distribution it was fitted on: the env
    configuration selects it, not a suite's name): the one fitted on ``suite``'s
    validation split if there is one (so a published row reproduces), else the newest."""
    found = []
    for name, path in sorted(packaged_calibrations().items(), key=lambda kv: _version_key(kv[0])):
        cal = load_calibration(path)
        if cal.env_kwargs == dict(env_kwargs):
            if suite is not None and cal.suite == suite:
                return cal
            found.append((name, cal))
    if not found:
        raise ValueError(
            f"no packaged calibration for the env configuration {env_kwargs}: run "
            "'scara-fault calibrate --suite NAME --out FILE' and pass 'analytic-calibrated:FILE'"
        )
    return found[-1][1]
