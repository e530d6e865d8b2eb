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
import importlib
import io
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from scara_fault._core import FAULT_KIND_TABLE, ISOLATED_CATEGORIES, TRUTH_FIELDS
from scara_fault.policies import AnalyticFTC, NoFTC, RandomPolicy
from scara_fault.suites import Suite, get_suite
from scara_fault.vector import MAX_ENVS, ScaraFaultVectorEnv, check_count

__all__ = [
    "EpisodeMetrics",
    "Summary",
    "evaluate",
    "load_policy",
    "run_benchmark",
    "kind_table",
    "markdown_table",
    "episode_outcome",
    "isolation_outcome",
    "summarize",
    "BASELINES",
    "DELAY_SCALE",
]

#: Delay (s) at which a detection's episode score has fallen to 100/e.
DELAY_SCALE = 0.25
#: Threshold (rad/s) of the ``analytic-fixed`` baseline per suite. With modelling
#: uncertainty (``standard``, ``hard``) it is 0.2, about the fixed threshold with the
#: highest detection rate in ``threshold_comparison`` (randomized preset, seeds
#: 700000+, disjoint from every suite seed): the kernel default 0.02 raises an alarm in
#: nearly every such episode. With the exact model (``paper``) it is the kernel default.
DEFAULT_FIXED_THRESHOLD = {"paper": 0.02, "standard": 0.2, "hard": 0.2}
#: Baseline policy specs understood by :func:`load_policy`.
BASELINES = ("analytic-adaptive", "analytic-fixed", "noftc", "random")
ScoredRole = Literal["supervisor", "isolator"]
"""The roles the benchmark scores (the agent decides when to engage)."""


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


def _episode_score(healthy: bool, outcome: str, delay: float) -> float:
    if healthy:
        return 100.0 if outcome == "correct" else 0.0
    return float(100.0 * np.exp(-delay / DELAY_SCALE)) if outcome == "detected" else 0.0


class _Callable:
    """Adapt a plain ``fn(obs) -> actions`` to the ``predict`` interface."""

    def __init__(self, fn: Callable[[np.ndarray], Any], role: str) -> None:
        self.fn = fn
        self.role = role

    def predict(
        self, observation: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ):
        return self.fn(observation), state


def _is_file_spec(spec: str) -> bool:
    return spec.endswith((".zip", ".npz")) or os.sep in spec


def policy_label(spec: Any) -> str:
    """The name a policy spec is reported under, without loading anything:
    ``runs/ppo-supervisor/policy.npz`` is ``ppo-supervisor (npz)``,
    ``pkg.mod:Policy`` is ``Policy``."""
    if not isinstance(spec, str):
        return getattr(spec, "name", None) or getattr(spec, "__name__", None) or type(spec).__name__
    if _is_file_spec(spec):
        path = Path(spec)
        return f"{path.parent.name or path.stem} ({path.suffix[1:]})"
    if ":" in spec and not spec.startswith("analytic-fixed"):
        return spec.partition(":")[2]
    return spec


def check_policy_spec(spec: str, role: str = "supervisor") -> None:
    """Validate a policy spec string without importing or unpickling anything (the
    study validates its specs with this): a baseline name, an existing model file or
    a well-formed ``module:attribute``. Raises ValueError / FileNotFoundError."""
    import re

    if spec in BASELINES or spec.startswith("analytic-fixed"):
        if spec.startswith("analytic-fixed:"):
            try:
                float(spec.partition(":")[2])
            except ValueError:
                raise ValueError(f"policy {spec!r}: the fixed threshold must be a number") from None
        return
    if _is_file_spec(spec):
        if not Path(spec).is_file():
            raise FileNotFoundError(f"policy file {spec!r} does not exist")
        return
    name = r"[A-Za-z_][A-Za-z0-9_]*"
    if re.fullmatch(rf"{name}(\.{name})*:{name}(\.{name})*", spec):
        return
    raise ValueError(
        f"unknown policy {spec!r}: expected one of {list(BASELINES)}, 'analytic-fixed:<threshold>', "
        "a .zip (stable-baselines3) or .npz (scara-fault MLP) model file, or 'module:attribute'"
    )


def unique_labels(specs: Sequence[Any]) -> list[str]:
    """The labels of ``specs``; raises ValueError naming both when two coincide (two
    model files with the same folder name would otherwise share one row)."""
    labels: dict[str, Any] = {}
    for spec in specs:
        label = policy_label(spec)
        if label in labels:
            raise ValueError(
                f"policies {labels[label]!r} and {spec!r} would both be reported as {label!r}; "
                "give one of them another file or folder name"
            )
        labels[label] = spec
    return list(labels)


VECNORMALIZE_CHOICES = ("load", "ignore")


def load_policy(
    spec: Any,
    role: str = "supervisor",
    env: Any = None,
    suite: str = "standard",
    *,
    vecnormalize: str | None = None,
) -> tuple[str, Any]:
    """Resolve a policy spec to ``(name, policy)``.

    ``spec`` may be an object with ``predict``, a callable ``fn(obs) -> actions``, a
    baseline name (``analytic-adaptive``, ``analytic-fixed`` or ``analytic-fixed:0.05``,
    ``noftc``, ``random``), a stable-baselines3 model file (``.zip``, PPO or DQN;
    needs the ``train`` extra) or ``"package.module:attribute"``.

    Loading runs code for two kinds of spec, which is why both must be named
    explicitly: ``module:attribute`` imports the module, and a ``.zip`` is unpickled
    by stable-baselines3 (cloudpickle). A ``vecnormalize.pkl`` next to a ``.zip`` is a
    pickle too: it is loaded only with ``vecnormalize="load"``, skipped with
    ``"ignore"``, and with the default ``None`` its presence is an error (a policy
    scored without the normalisation it was trained with scores nonsense). ``.npz``
    policies are loaded with ``allow_pickle=False`` and run no code.
    """
    if vecnormalize not in (None, *VECNORMALIZE_CHOICES):
        raise ValueError(f"vecnormalize = {vecnormalize!r}: expected None, 'load' or 'ignore'")
    if hasattr(spec, "predict"):
        return getattr(spec, "name", type(spec).__name__), spec
    if callable(spec):
        return getattr(spec, "__name__", "callable"), _Callable(spec, role)
    if not isinstance(spec, str):
        raise TypeError(f"policy must be a name, a path, a callable or have predict(), got {type(spec).__name__}")
    if spec == "analytic-adaptive":
        return spec, AnalyticFTC(env, role=role, threshold="adaptive")
    if spec.startswith("analytic-fixed"):
        _, _, value = spec.partition(":")
        try:
            thr = float(value) if value else DEFAULT_FIXED_THRESHOLD.get(suite, 0.2)
        except ValueError:
            raise ValueError(f"policy {spec!r}: the fixed threshold must be a number") from None
        return spec, AnalyticFTC(env, role=role, threshold="fixed", fixed_threshold=thr)
    if spec == "noftc":
        return spec, NoFTC(env, role=role)
    if spec == "random":
        return spec, RandomPolicy(env, role=role, seed=0)
    if _is_file_spec(spec):
        path = Path(spec)
        if not path.is_file():
            raise FileNotFoundError(f"policy file {spec!r} does not exist")
        label = policy_label(spec)
        if path.suffix == ".npz":
            from scara_fault.mlp import MLPPolicy

            return label, MLPPolicy.load(path, role=role)
        return label, _load_sb3(path, vecnormalize)
    if ":" in spec:
        check_policy_spec(spec, role)
        module, _, attr = spec.partition(":")
        try:
            obj: Any = importlib.import_module(module)
            for part in attr.split("."):
                obj = getattr(obj, part)
        except (ImportError, AttributeError) as exc:
            raise ValueError(f"cannot import policy {spec!r}: {exc}") from exc
        if isinstance(obj, type):
            obj = obj(env) if env is not None else obj()
        return policy_label(spec), load_policy(obj, role, env)[1]
    raise ValueError(
        f"unknown policy {spec!r}: expected one of {list(BASELINES)}, 'analytic-fixed:<threshold>', "
        "a .zip (stable-baselines3) or .npz (scara-fault MLP) model file, or 'module:attribute'"
    )


class _SB3Policy:
    """An SB3 model with the observation normalisation it was trained with (a
    ``vecnormalize.pkl`` next to the model file, when present)."""

    def __init__(self, model: Any, norm: Any = None) -> None:
        self.model = model
        self.norm = norm

    def predict(
        self, observation: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ):
        obs = np.asarray(observation, dtype=np.float64)
        if self.norm is not None:
            rms = self.norm.obs_rms
            obs = np.clip(
                (obs - rms.mean) / np.sqrt(rms.var + self.norm.epsilon), -self.norm.clip_obs, self.norm.clip_obs
            )
        return self.model.predict(
            obs.astype(np.float32), state=state, episode_start=episode_start, deterministic=deterministic
        )


def _load_sb3(path: Path, vecnormalize: str | None = None) -> Any:
    try:
        import stable_baselines3 as sb3
    except ImportError as exc:
        raise ImportError(f"loading {path} needs stable-baselines3: pip install 'scara-fault[train]'") from exc
    errors = []
    for algo in (sb3.PPO, sb3.DQN, sb3.A2C):
        try:
            model = algo.load(path, device="cpu")
            break
        except Exception as exc:  # noqa: BLE001 - try the next algorithm
            errors.append(f"{algo.__name__}: {exc}")
    else:
        raise ValueError(f"{path} is not a PPO, DQN or A2C model: {'; '.join(errors)}")
    _check_finite_model(model, path)
    norm = None
    stats = path.with_name("vecnormalize.pkl")
    if stats.is_file() and vecnormalize is None:
        raise ValueError(
            f"{stats} sits next to {path.name}: it is a pickle (loading it can run code), so it is not "
            "loaded unasked; pass --vecnormalize load to use it (a policy trained with it needs it) "
            "or --vecnormalize ignore"
        )
    if stats.is_file() and vecnormalize == "load":
        import pickle

        with stats.open("rb") as fh:
            norm = pickle.load(fh)  # noqa: S301 - asked for explicitly (vecnormalize="load")
    return _SB3Policy(model, norm)


def _check_finite_model(model: Any, path: Path) -> None:
    """Refuse a model whose weights hold NaN or inf (it would act, and score, at random)."""
    params = model.get_parameters().get("policy", {})
    bad = [k for k, v in params.items() if not bool(np.all(np.isfinite(v.detach().cpu().numpy())))]
    if bad:
        raise ValueError(f"{path}: the model's weights are not finite ({', '.join(bad[:3])})")


def _check_actions(a: Any, role: str, n: int, name: str) -> np.ndarray:
    a = np.asarray(a)
    want = (n,) if role == "supervisor" else (n, 3)
    if a.shape != want:
        raise ValueError(f"policy {name!r} returned actions of shape {a.shape}; the {role} role needs {want}")
    if a.dtype.kind not in "biu" and not (a.dtype.kind == "f" and np.all(np.isin(a, (0.0, 1.0)))):
        raise ValueError(f"policy {name!r} returned {a.dtype} actions; the {role} role needs 0/1 integers")
    if np.any((a != 0) & (a != 1)):
        raise ValueError(f"policy {name!r} returned actions outside {{0, 1}} for the {role} role")
    return a.astype(np.int64)


def evaluate(
    policy: Any,
    suite: str | Suite = "standard",
    *,
    role: ScoredRole = "supervisor",
    num_envs: int = 128,
    num_threads: int | None = None,
    progress: Any = None,
    name: str | None = None,
    vecnormalize: str | None = None,
) -> list[EpisodeMetrics]:
    """Run every episode of ``suite`` with ``policy``; one :class:`EpisodeMetrics` each.

    ``progress`` is an optional callable ``progress(episodes_done)``; ``vecnormalize``
    is passed to :func:`load_policy`.
    """
    if role not in ("supervisor", "isolator"):
        raise ValueError(f"role = {role!r}: the benchmark scores supervisors ('supervisor' or 'isolator')")
    check_count(num_envs, "num_envs", MAX_ENVS)
    s = get_suite(suite) if isinstance(suite, str) else suite
    n = min(int(num_envs), len(s.episodes))
    env = ScaraFaultVectorEnv(
        num_envs=n,
        role=role,
        max_episode_steps=s.max_episode_steps,
        autoreset_mode="disabled",
        ground_truth=True,
        num_threads=num_threads,
        **s.env_kwargs,
    )
    pname, pol = load_policy(policy, role, env, s.name, vecnormalize=vecnormalize)
    pname = name or pname
    out: list[EpisodeMetrics] = []
    try:
        for start in range(0, len(s.episodes), n):
            batch = s.episodes[start : start + n]
            results = rollout_batch(
                env, pol, pname, [e.seed for e in batch], [list(e.faults) for e in batch], s.max_episode_steps
            )
            for i, (ep, r) in enumerate(zip(batch, results, strict=True)):
                out.append(EpisodeMetrics(pname, s.id, start + i, ep.seed, ep.label, **r))
            if progress is not None:
                progress(len(out))
    finally:
        env.close()
    return out


def rollout_batch(
    env: ScaraFaultVectorEnv,
    policy: Any,
    name: str,
    seeds: Sequence[int],
    faults: Sequence[list[dict[str, Any]]],
    max_steps: int,
    configs: Sequence[dict[str, Any]] | None = None,
    record_plant: bool = False,
) -> list[dict[str, Any]]:
    """Run one batch of episodes (at most ``env.num_envs``; the rest of the sub-envs
    repeat the last episode and are ignored) to their end and score each: the fields of
    :class:`EpisodeMetrics` from ``healthy`` on. ``configs`` gives each its env kwargs;
    ``record_plant`` adds the true plant each episode simulated (``plant_l1``, ...,
    ``plant_disturbance3``, from the kernel's ``plant_*`` ground truth at the reset)."""
    n, k = env.num_envs, len(seeds)
    pad = [k - 1] * (n - k)
    idx = list(range(k)) + pad
    if configs is not None:
        env.configure([configs[i] for i in idx])
    obs, info = env.reset(seed=[seeds[i] for i in idx], options={"faults_per_env": [faults[i] for i in idx]})
    plant: list[dict[str, float]] = [{} for _ in range(k)]
    if record_plant:
        gt0 = env.ground_truth()
        for key in (name for name, *_ in TRUTH_FIELDS if name.startswith("plant_")):
            for i in range(k):
                plant[i].update({f"{key}{j + 1}": float(v) for j, v in enumerate(gt0[key][i])})
    if hasattr(policy, "reset_episodes"):  # per-episode random streams (RandomPolicy)
        policy.reset_episodes([seeds[i] for i in idx])
    role = env.role
    onset = np.where(np.isfinite(info["fault_onset"]), info["fault_onset"], 0.0)  # healthy: all of it
    alive = np.ones(n, dtype=bool)
    sq = np.zeros((n, 3))
    cnt = np.zeros(n)
    ret = np.zeros(n)
    for _ in range(max_steps):
        action, _ = policy.predict(obs, deterministic=True)
        obs, rew, term, trunc, info = env.step(_check_actions(action, role, n, name))
        ret += np.where(alive, rew, 0.0)
        post = alive & (info["time"] > onset)
        sq += info["tracking_sq"] * post[:, None]
        cnt += post
        alive &= ~(term | trunc)
        if not alive.any():
            break
    gt = env.ground_truth()
    out = []
    for i in range(k):
        healthy = not faults[i]
        # Tables (CSV, Parquet) say "never" with NaN, the envs' info with +inf.
        eng = _missing_as_nan(gt["engage_time"][i])
        t0 = _missing_as_nan(gt["fault_onset"][i])
        outcome = episode_outcome(healthy, eng, t0)
        delay = eng - t0 if outcome == "detected" else float("nan")
        true_joints = {int(f["joint"]) for f in faults[i]}
        true_classes = {(int(f["joint"]), FAULT_KIND_TABLE[f["kind"]]["class"]) for f in faults[i]}
        isolated, isolation = float("nan"), ""
        if role == "isolator" and outcome == "detected":
            named = {j for j in range(3) if gt["engaged_joints"][i][j] > 0.5}
            isolation = isolation_outcome(named, true_joints)
            isolated = float(isolation == "correct")
        # The kernel's isolation bank, on faulty episodes its alarm detected.
        bank_joint = bank_class = ""
        alarm = _missing_as_nan(gt["alarm_time"][i])
        if not healthy and not np.isnan(alarm) and alarm >= t0:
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
        out.append(
            {
                "healthy": healthy,
                "onset": t0,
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
                "score": _episode_score(healthy, outcome, delay),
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
    ``detected`` (first engagement at or after the first onset), ``premature`` (before
    it) or ``missed`` (never). NaN (tables) or +inf (env info) mean "never"."""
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


@dataclass
class Summary:
    """Aggregate metrics of one policy on one suite: ``{metric: (value, ci_low, ci_high)}``."""

    policy: str
    suite: str
    episodes: int
    metrics: dict[str, tuple[float, float, float]]


def _bootstrap(values: np.ndarray, stat: Callable[[np.ndarray], float], rng: np.random.Generator, n: int) -> tuple:
    values = np.asarray(values, dtype=np.float64)
    values = values[~np.isnan(values)]
    if values.size == 0:
        return (float("nan"),) * 3
    point = stat(values)
    idx = rng.integers(0, values.size, size=(n, values.size))
    boots = np.array([stat(values[row]) for row in idx])
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return float(point), float(lo), float(hi)


def summarize(metrics: Sequence[EpisodeMetrics], resamples: int = 2000, seed: int = 0) -> Summary:
    """Aggregate episodes of one policy on one suite, with 95 % bootstrap CIs."""
    if not metrics:
        raise ValueError("no episodes to summarize")
    rng = np.random.default_rng(seed)
    healthy = np.array([m.healthy for m in metrics])
    outcome = np.array([m.outcome for m in metrics])
    faulty = ~healthy
    delay = np.array([m.delay for m in metrics])
    score = np.array([m.score for m in metrics])
    res: dict[str, tuple[float, float, float]] = {}

    def b(name: str, values: np.ndarray, stat: Callable[[np.ndarray], float] = np.mean) -> None:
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
    b("mean_delay", delay[faulty])
    b("median_delay", delay[faulty], np.median)
    b("isolation_accuracy", np.array([m.isolated for m in metrics]))
    for j in (1, 2, 3):
        b(f"rmse_q{j}", np.array([getattr(m, f"rmse_q{j}") for m in metrics if not m.healthy]))
    b("return", np.array([m.episode_return for m in metrics]))
    # Composite: equal weight to the healthy and the faulty class, resampled within each.
    sh, sf = score[healthy], score[faulty]

    def composite(h: np.ndarray, f: np.ndarray) -> float:
        parts = [x.mean() for x in (h, f) if x.size]
        return float(np.mean(parts))

    point = composite(sh, sf)
    boots = [
        composite(
            sh[rng.integers(0, sh.size, sh.size)] if sh.size else sh,
            sf[rng.integers(0, sf.size, sf.size)] if sf.size else sf,
        )
        for _ in range(resamples)
    ]
    lo, hi = np.percentile(boots, [2.5, 97.5])
    res["score"] = (point, float(lo), float(hi))
    return Summary(metrics[0].policy, metrics[0].suite, len(metrics), res)


_TABLE_METRICS = (
    ("score", "score", "{:.1f}"),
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
    ("rmse_q1", "RMSE q1", "{:.2e}"),
    ("rmse_q2", "RMSE q2", "{:.2e}"),
    ("rmse_q3", "RMSE q3", "{:.2e}"),
    ("return", "return", "{:.1f}"),
)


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
) -> list[tuple[float, float, float]]:
    """``(threshold, false_alarm_rate, mean_delay)`` of the fixed-threshold analytic FTC."""
    out = []
    for thr in thresholds:
        s = summarize(evaluate(f"analytic-fixed:{thr}", suite, role=role, num_envs=num_envs), resamples=10)
        out.append((float(thr), s.metrics["false_alarm_rate"][0], s.metrics["mean_delay"][0]))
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
    try:
        for suite in suites:
            for policy in policies:
                done = [0]

                def tick(n: int, done: list[int] = done) -> None:
                    if bar is not None:
                        bar.update(n - done[0])
                    done[0] = n

                eps = evaluate(policy, suite, role=role, num_envs=num_envs, progress=tick, vecnormalize=vecnormalize)
                episodes.extend(eps)
                summaries.append(summarize(eps))
    finally:
        if bar is not None:
            bar.close()
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".partial-", dir=out))
        try:
            (tmp / "episodes.csv").write_text(_csv_text([asdict(e) for e in episodes]))
            rows = []
            for summary in summaries:
                row: dict[str, Any] = {"suite": summary.suite, "policy": summary.policy, "episodes": summary.episodes}
                for k, (v, lo, hi) in summary.metrics.items():
                    row[k], row[k + "_ci_low"], row[k + "_ci_high"] = v, lo, hi
                rows.append(row)
            (tmp / "summary.csv").write_text(_csv_text(rows))
            (tmp / "summary.md").write_text(markdown_table(summaries) + "\n\n" + kind_table(episodes) + "\n")
            for f in tmp.iterdir():  # the tables land first: a failing plot cannot lose them
                os.replace(f, out / f.name)
            if plots:
                curve = tradeoff_curve(suites[0], tradeoff_thresholds, role, num_envs) if tradeoff_thresholds else None
                from scara_fault.plots import benchmark_plots

                benchmark_plots(tmp, summaries, episodes, curve)
                for f in tmp.iterdir():
                    os.replace(f, out / f.name)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return summaries, episodes
