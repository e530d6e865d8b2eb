"""Rolling out a batch of episodes and scoring each: the one definition of an episode's
outcome (:func:`episode_outcome`), of an isolator's (:func:`isolation_outcome`) and of
the episode score, used by the benchmark, the studies and the threshold comparison.

First-alarm semantics: the supervisor's first engagement is its alarm. Score v3 counts
from **activation**, the first time a fault acts (its torque or its sensor error
nonzero: ``info["fault_activation"]``), not from the nominal onset: faulty episodes end
``detected`` (engaged at or after the first activation), ``premature`` (before it) or
``missed`` (never engaged); an episode whose faults never act within it (an actuator
saturation whose limit is never reached, a region the state never enters) is a healthy
one (``healthy`` True, ``inert`` True): engaging in it is a false alarm. Healthy
episodes end ``false_alarm`` or ``correct``.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode
from threadpoolctl import threadpool_limits

from scara_fault._core import CONFIG_TABLE, FAULT_KIND_TABLE, ISOLATED_CATEGORIES, MAX_POLICIES, TRUTH_FIELDS
from scara_fault.layout import action_space_spec
from scara_fault.vector import ScaraFaultVectorEnv

__all__ = [
    "DELAY_SCALE",
    "EpisodeMetrics",
    "episode_outcome",
    "episode_score",
    "isolation_outcome",
    "rollout_batch",
    "rollout_policies",
]

#: Delay (s) at which a detection's episode score has fallen to 100/e: the kernel's
#: ``score_delay_scale`` default, which the ``reward_mode="score"`` reward uses too.
DELAY_SCALE = float({key: default for key, default, *_ in CONFIG_TABLE}["score_delay_scale"])


@dataclass
class EpisodeMetrics:
    """Metrics of one benchmark episode (see the module docstring)."""

    policy: str
    suite: str
    index: int
    seed: int
    label: str
    healthy: bool
    onset: float
    activation: float
    inert: bool
    fault_class: str
    engage_time: float
    alarm_time: float
    outcome: str
    delay: float
    isolated: float
    isolation: str
    bank_joint: str
    bank_class: str
    rmse_q1: float
    rmse_q2: float
    rmse_q3: float
    episode_return: float
    diverged: bool
    score: float
    iso_score: float
    faults_acted: int
    faults_detected: int
    score_v2: float


def episode_score(healthy: bool, outcome: str, delay: float, scale: float = DELAY_SCALE) -> float:
    """100 for a correct healthy episode, ``100 exp(-delay / scale)`` for a detected
    fault (``scale``: :data:`DELAY_SCALE` unless the sensitivity table varies it), 0
    otherwise (the composite score averages healthy and faulty means)."""
    if healthy:
        return 100.0 if outcome == "correct" else 0.0
    # The C library's exp (NumPy's depends on the CPU: AVX-512 rounds differently).
    return 100.0 * math.exp(-delay / scale) if outcome == "detected" else 0.0


def _check_actions(a: Any, role: str, n: int, name: str) -> np.ndarray:
    a = np.asarray(a)
    space = action_space_spec(role)
    want = (n,) if space["kind"] == "Discrete" else (n, space["width"])
    if a.shape != want:
        raise ValueError(f"policy {name!r} returned actions of shape {a.shape}; the {role} role needs {want}")
    if space["kind"] == "Box":
        if a.dtype.kind not in "biuf" or not np.all(np.isfinite(a)):
            raise ValueError(f"policy {name!r} returned non-finite or non-numeric controller actions")
        return a.astype(np.float64)
    if a.dtype.kind not in "biu" and not (a.dtype.kind == "f" and np.all(np.isin(a, (0.0, 1.0)))):
        raise ValueError(f"policy {name!r} returned {a.dtype} actions; the {role} role needs 0/1 integers")
    if np.any((a != 0) & (a != 1)):
        raise ValueError(f"policy {name!r} returned actions outside {{0, 1}} for the {role} role")
    return a.astype(np.int64)


def _takes_state(predict: Any) -> bool:
    """Whether ``predict`` takes SB3's ``state`` and ``episode_start`` keywords."""
    try:
        params = inspect.signature(predict).parameters
    except (TypeError, ValueError):
        return False
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return True
    return "state" in params and "episode_start" in params


def rollout_batch(
    env: ScaraFaultVectorEnv,
    policy: Any,
    name: str,
    seeds: Sequence[int],
    faults: Sequence[list[dict[str, Any]]],
    max_steps: int,
    configs: Sequence[dict[str, Any]] | None = None,
    record_plant: bool = False,
    peak_trace: list[tuple[np.ndarray, np.ndarray]] | None = None,
    native: bool = True,
) -> list[dict[str, Any]]:
    """Run one batch of episodes (at most ``env.num_envs``; the rest of the sub-envs
    repeat the last episode and are ignored) to their end and score each: the fields of
    :class:`EpisodeMetrics` from ``healthy`` on. ``configs`` gives each its env kwargs;
    ``record_plant`` adds the true plant each episode simulated (``plant_l1``, ...,
    ``plant_disturbance3``, from the kernel's ``plant_*`` ground truth at the reset).
    ``peak_trace`` (supervisor role), a list, gets one ``(times, peaks)`` per episode:
    the time of every observation the policy acted on and the largest
    ``peak_residual`` entry in it (what a fixed-threshold supervisor compares with its
    threshold; :func:`scara_fault.benchmark.tradeoff_from_traces`).

    A policy the kernel has a copy of (its ``native_rule()``: the analytic FTC,
    NoFTC) runs in the kernel, whole episodes in one call (``CoreBatch.rollout``),
    unless ``native=False``: the same numbers, bit for bit, without returning to
    Python between steps."""
    if peak_trace is not None and env.role != "supervisor":
        raise ValueError(f"peak_trace needs the supervisor role, not {env.role!r}")
    traces = None if peak_trace is None else [peak_trace]
    return rollout_policies(env, [(name, policy)], seeds, faults, max_steps, configs, record_plant, traces, native)[0]


def rollout_policies(
    env: ScaraFaultVectorEnv,
    policies: Sequence[tuple[str, Any]],
    seeds: Sequence[int],
    faults: Sequence[list[dict[str, Any]]],
    max_steps: int,
    configs: Sequence[dict[str, Any]] | None = None,
    record_plant: bool = False,
    peak_traces: Sequence[list[tuple[np.ndarray, np.ndarray]]] | None = None,
    native: bool = True,
) -> list[list[dict[str, Any]]]:
    """:func:`rollout_batch` of each ``(name, policy)`` of ``policies`` on the same
    episodes: one list of rows per policy, in order (``peak_traces``: one list per
    policy). The policies the kernel has a copy of run in one call: each episode is
    stepped once for all of them while their actions agree, and forked where they
    first differ (a study's analytic FTC and NoFTC share every episode the FTC never
    engages in, and the rest up to the engagement); every row is the one a rollout of
    that policy alone gives, bit for bit."""
    if peak_traces is not None and len(peak_traces) != len(policies):
        raise ValueError(f"peak_traces has {len(peak_traces)} lists; expected one per policy ({len(policies)})")
    if peak_traces is not None and env.role != "supervisor":
        raise ValueError(f"peak_traces needs the supervisor role, not {env.role!r}")
    out: list[list[dict[str, Any]] | None] = [None] * len(policies)
    rules = [_native_rule(pol, env) if native else None for _, pol in policies]
    kernel = [(j, r) for j, r in enumerate(rules) if r is not None]
    for chunk in [kernel[i : i + MAX_POLICIES] for i in range(0, len(kernel), MAX_POLICIES)]:
        group = [j for j, _ in chunk]
        k, plant, onset = _start(env, seeds, faults, configs, record_plant)
        res = env._core.rollout([r for _, r in chunk], max_steps, onset, trace=peak_traces is not None)
        for slot, j in enumerate(group):
            truth = _truth_info(env, res["truth"][slot])
            gt = {key: np.array(truth[key]) for key, *_ in TRUTH_FIELDS}
            if peak_traces is not None:
                steps, tt, pp = res["steps"][slot], res["trace_time"][slot], res["trace_peak"][slot]
                peak_traces[j].extend((tt[i, : steps[i]], pp[i, : steps[i]]) for i in range(k))
            cnt = res["post_steps"][slot].astype(np.float64)
            out[j] = _score(faults, env.role, gt, res["episode_return"][slot], res["track_sq"][slot], cnt, plant, k)
    for j, (name, pol) in enumerate(policies):
        if out[j] is None:
            trace = None if peak_traces is None else peak_traces[j]
            out[j] = _loop(env, pol, name, seeds, faults, max_steps, configs, record_plant, trace)
    return [rows for rows in out if rows is not None]


def _start(
    env: ScaraFaultVectorEnv,
    seeds: Sequence[int],
    faults: Sequence[list[dict[str, Any]]],
    configs: Sequence[dict[str, Any]] | None,
    record_plant: bool,
) -> tuple[int, list[dict[str, float]], np.ndarray]:
    """Configure and reset ``env`` for the batch: the episode count, each episode's
    true plant (``record_plant``) and the time after which its tracking error counts
    (the first fault onset; healthy: all of it)."""
    k = len(seeds)
    idx = _padded(k, env.num_envs)
    if configs is not None:
        env.configure([configs[i] for i in idx])
    _, info = env.reset(seed=[seeds[i] for i in idx], options={"faults_per_env": [faults[i] for i in idx]})
    plant: list[dict[str, float]] = [{} for _ in range(k)]
    if record_plant:
        # The env (ground_truth=True, as the rest of this module needs) puts the truth
        # of the reset into its info.
        for key in (name for name, *_ in TRUTH_FIELDS if name.startswith("plant_")):
            for i in range(k):
                plant[i].update({f"{key}{j + 1}": float(v) for j, v in enumerate(info[key][i])})
    onset = np.where(np.isfinite(info["fault_onset"]), info["fault_onset"], 0.0)
    return k, plant, onset


def _padded(k: int, n: int) -> list[int]:
    """The episode each of ``n`` sub-envs runs for ``k <= n`` episodes: the rest
    repeat the last one."""
    return list(range(k)) + [k - 1] * (n - k)


def _truth_info(env: ScaraFaultVectorEnv, truth: np.ndarray) -> dict[str, Any]:
    """A truth buffer (``num_envs x TRUTH_DIM``) as the env's info entries."""
    info: dict[str, Any] = {}
    env._add_truth(info, fetch=False, truth=truth)
    return info


def _loop(
    env: ScaraFaultVectorEnv,
    policy: Any,
    name: str,
    seeds: Sequence[int],
    faults: Sequence[list[dict[str, Any]]],
    max_steps: int,
    configs: Sequence[dict[str, Any]] | None,
    record_plant: bool,
    peak_trace: list[tuple[np.ndarray, np.ndarray]] | None,
) -> list[dict[str, Any]]:
    """:func:`rollout_batch` through the vector env's step loop."""
    k, plant, onset = _start(env, seeds, faults, configs, record_plant)
    obs, info = env._stacked().copy(), env.ground_truth()
    n = env.num_envs
    if hasattr(policy, "reset_episodes"):  # per-episode random streams (RandomPolicy)
        policy.reset_episodes([seeds[i] for i in _padded(k, n)])
    role = env.role
    alive = np.ones(n, dtype=bool)
    sq = np.zeros((n, 3))
    cnt = np.zeros(n)
    ret = np.zeros(n)
    # Each episode's ground truth as it ended: a sub-env that ends early (diverged) is
    # autoreset on the next step, so the truth after the loop would be its next episode's.
    gt = {key: np.array(info[key]) for key, *_ in TRUTH_FIELDS}
    # Recurrent policies (SB3's predict protocol) carry their state; every episode starts here.
    stateful = _takes_state(policy.predict)
    state: Any = None
    start = np.ones(n, dtype=bool)
    if peak_trace is not None:
        from scara_fault.layout import obs_slice

        peak_at = obs_slice(role, "peak_residual")  # newest observation first when stacked
        times: list[np.ndarray] = []
        peaks: list[np.ndarray] = []
        acted: list[np.ndarray] = []
    # The policy's BLAS on one thread: the kernel's workers own the cores during a step,
    # and OpenBLAS's idle threads spin on them (small matmuls gain nothing from threads).
    with threadpool_limits(limits=1, user_api="blas"):
        for _ in range(max_steps):
            if stateful:
                action, state = policy.predict(obs, state=state, episode_start=start, deterministic=True)
                start = np.zeros(n, dtype=bool)
            else:
                action, _ = policy.predict(obs, deterministic=True)
            if peak_trace is not None:
                times.append(np.asarray(info["time"], dtype=np.float64).copy())
                peaks.append(np.max(obs[:, peak_at], axis=1))
                acted.append(alive.copy())
            obs, rew, term, trunc, info = env.step(_check_actions(action, role, n, name))
            ret += np.where(alive, rew, 0.0)
            post = alive & (info["time"] > onset)
            sq += info["tracking_sq"] * post[:, None]
            cnt += post
            ended = alive & (term | trunc)
            if ended.any():
                for key in gt:
                    gt[key][ended] = info[key][ended]
            alive &= ~ended
            if not alive.any():
                break
    for key in gt:  # episodes still running when max_steps ran out
        gt[key][alive] = info[key][alive]
    if peak_trace is not None:
        tt, pp, aa = np.array(times), np.array(peaks), np.array(acted)
        peak_trace.extend((tt[aa[:, i], i], pp[aa[:, i], i]) for i in range(k))
    return _score(faults, role, gt, ret, sq, cnt, plant, k)


def _native_rule(policy: Any, env: ScaraFaultVectorEnv) -> tuple[str, tuple[float, ...] | None] | None:
    """``policy``'s kernel copy, if it has one and ``env`` can run it (the policy's
    role, observations without a history stack, no autoreset)."""
    get = getattr(policy, "native_rule", None)
    rule = get() if callable(get) else None
    if rule is None or getattr(policy, "role", None) != env.role:
        return None
    return rule if env.history == 1 and env.autoreset_mode == AutoresetMode.DISABLED else None


def _score(
    faults: Sequence[list[dict[str, Any]]],
    role: str,
    gt: dict[str, np.ndarray],
    ret: np.ndarray,
    sq: np.ndarray,
    cnt: np.ndarray,
    plant: list[dict[str, float]],
    k: int,
) -> list[dict[str, Any]]:
    """Each of the first ``k`` episodes' row from its truth at the end and its sums."""
    out = []
    for i in range(k):
        # Tables (CSV, Parquet) say "never" with NaN, the envs' info with +inf.
        eng = _missing_as_nan(gt["engage_time"][i])
        t0 = _missing_as_nan(gt["fault_onset"][i])
        acts = [float(a) for a in gt["fault_activation"][i][: len(faults[i])]]
        acted = [(f, a) for f, a in zip(faults[i], acts, strict=True) if np.isfinite(a)]
        healthy = not acted  # a fault that never acts leaves the episode healthy
        inert = bool(faults[i]) and healthy
        ta = min((a for _, a in acted), default=float("nan"))
        outcome = episode_outcome(healthy, eng, ta)
        delay = eng - ta if outcome == "detected" else float("nan")
        true_joints = {int(f["joint"]) for f, _ in acted}
        true_classes = {(int(f["joint"]), FAULT_KIND_TABLE[f["kind"]]["class"]) for f, _ in acted}
        isolated, isolation = float("nan"), ""
        named = {j for j in range(3) if gt["engaged_joints"][i][j] > 0.5}
        if role == "isolator" and outcome == "detected":
            isolation = isolation_outcome(named, true_joints)
            isolated = float(isolation == "correct")
        # The kernel's isolation bank, on faulty episodes its alarm detected.
        bank_joint = bank_class = ""
        alarm = _missing_as_nan(gt["alarm_time"][i])
        if not healthy and not np.isnan(alarm) and alarm >= ta:
            bj = int(gt["isolated_joint"][i])
            cat = _CATEGORY[int(gt["isolated_category"][i])]
            if bj < 0:
                bank_joint = bank_class = "undecided"
            else:
                bank_joint = "correct" if int(bj) in true_joints else "wrong"
                if cat is None:
                    bank_class = "undecided"
                else:
                    bank_class = "correct" if (int(bj), cat) in true_classes else "wrong"
        rmse = np.sqrt(sq[i] / max(cnt[i], 1.0))
        score = episode_score(healthy, outcome, delay)
        # Per fault: a detected episode's engagement covers every fault that acted (the
        # supervisor's is global); an isolator must also name the fault's joint.
        if outcome == "detected":
            hit = [f for f, _ in acted if role != "isolator" or int(f["joint"]) in named]
        else:
            hit = []
        # Isolation-aware: a detection counts only with the right joint (the isolator's
        # named joints, or the kernel bank's for the other roles).
        right = isolation == "correct" if role == "isolator" else bank_joint == "correct"
        iso_score = score if healthy or right else 0.0
        # v2: from the nominal onset, every drawn fault making the episode faulty.
        out_v2 = episode_outcome(not faults[i], eng, t0)
        score_v2 = episode_score(not faults[i], out_v2, eng - t0 if out_v2 == "detected" else float("nan"))
        first = faults[i][0]["kind"] if faults[i] else ""
        out.append(
            {
                "healthy": healthy,
                "onset": t0,
                "activation": ta,
                "inert": inert,
                "fault_class": FAULT_KIND_TABLE[first]["class"] if first else "",
                "engage_time": eng,
                "alarm_time": alarm,
                "outcome": outcome,
                "delay": delay,
                "isolated": isolated,
                "isolation": isolation,
                "bank_joint": bank_joint,
                "bank_class": bank_class,
                "rmse_q1": float(rmse[0]),
                "rmse_q2": float(rmse[1]),
                "rmse_q3": float(rmse[2]),
                "episode_return": float(ret[i]),
                "diverged": bool(gt["diverged"][i]),
                "score": score,
                "iso_score": iso_score,
                "faults_acted": len(acted),
                "faults_detected": len(hit),
                "score_v2": score_v2,
                **plant[i],
            }
        )
    return out


_CATEGORY = (None, *ISOLATED_CATEGORIES[1:])  # code 0 is "undecided"


def _missing_as_nan(t: Any) -> float:
    t = float(t)
    return t if np.isfinite(t) else float("nan")


def episode_outcome(healthy: bool, engage_time: float, onset: float) -> str:
    """The one definition of an episode's detection outcome (first-alarm semantics):
    healthy episodes are ``correct`` or ``false_alarm`` (any engagement); faulty ones
    ``detected`` (first engagement at or after ``onset``, the first activation in score
    v3), ``premature`` (before it) or ``missed`` (never). NaN (tables) or +inf (env
    info) mean "never"."""
    never = not np.isfinite(engage_time)
    if healthy:
        return "correct" if never else "false_alarm"
    if never:
        return "missed"
    return "detected" if engage_time >= onset else "premature"


def isolation_outcome(named: set[int], faulty: set[int]) -> str:
    """An isolator's final named joints against the faulty ones: ``correct`` (equal),
    ``undecided`` (nothing named, or a strict superset: ambiguous but containing the
    truth) or ``wrong`` (a faulty joint missing)."""
    if named == faulty:
        return "correct"
    if not named or named > faulty:
        return "undecided"
    return "wrong"
