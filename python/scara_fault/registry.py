"""The policy registry: baseline names and model files to policies, with the checks
that run before anything is loaded (loading a model file runs code; see the README's
Security section)."""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from scara_fault.layout import OBSERVATIONS, ObservationKind, check_observation
from scara_fault.policies import AnalyticFTC, NoFTC, RandomPolicy, with_prior

__all__ = [
    "BASELINES",
    "CALIBRATED",
    "is_baseline",
    "packaged_models",
    "resolve_policy",
    "DEFAULT_FIXED_THRESHOLD",
    "VECNORMALIZE_CHOICES",
    "check_policy_spec",
    "load_policy",
    "policy_history",
    "policy_observation",
    "policy_prior",
    "policy_role",
    "policy_label",
    "unique_labels",
]

#: Threshold (rad/s) of the ``analytic-fixed`` baseline per suite. With modelling
#: uncertainty (``standard``, ``hard``) it is 0.2, about the fixed threshold with the
#: highest detection rate in ``threshold_comparison`` (randomized preset, seeds
#: 700000+, disjoint from every suite seed): the kernel default 0.02 raises an alarm in
#: nearly every such episode. With the exact model (``paper``) it is the kernel default.
DEFAULT_FIXED_THRESHOLD = {"paper": 0.02, "standard": 0.2, "hard": 0.2}

#: Baseline policy specs understood by :func:`load_policy`.
BASELINES = ("analytic-adaptive", "analytic-calibrated", "analytic-fixed", "noftc", "random")

#: ``analytic-calibrated:FILE`` names a calibration file (``scara-fault calibrate``).
CALIBRATED = "analytic-calibrated"


def is_baseline(spec: str) -> bool:
    """Whether ``spec`` names a baseline (``analytic-fixed:THR`` and
    ``analytic-calibrated:FILE`` included): its behaviour is the package's, it runs no
    code of the user's."""
    return spec in BASELINES or spec.startswith(("analytic-fixed:", CALIBRATED + ":"))


def packaged_models() -> dict[str, Path]:
    """The trained models shipped in the wheel (``scara_fault/models/NAME/policy.npz``,
    torch-free, each with its ``train.json``), by name: ``load_policy(NAME)``,
    ``--policy NAME`` and a study spec's ``policies`` accept the name."""
    from importlib.resources import files

    root = files("scara_fault") / "models"
    found = {}
    for d in root.iterdir():
        npz = d / "policy.npz"
        if npz.is_file():
            found[d.name] = Path(str(npz))
    return dict(sorted(found.items()))


def resolve_policy(spec: Any) -> Any:
    """A packaged model's name as the path of its ``policy.npz``; anything else as it is."""
    if isinstance(spec, str) and spec in _PACKAGED:
        return str(_PACKAGED[spec])
    return spec


class _Callable:
    """Adapt a plain ``fn(obs) -> actions`` to the ``predict`` interface."""

    def __init__(self, fn: Callable[[np.ndarray], Any], role: str) -> None:
        self.fn = fn
        self.role = role

    def predict(
        self, observation: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ):
        return self.fn(observation), state


def _training_record(spec: Any, key: str, default: Any) -> Any:
    """``key`` as a policy file records it: in a ``.npz`` export, or in the
    ``train.json`` next to a ``.zip``; ``default`` for everything else (baselines,
    objects, files without the record). Reads no pickle."""
    if not isinstance(spec, (str, os.PathLike)):
        return default
    path = Path(resolve_policy(spec))
    try:
        if path.suffix == ".npz" and path.is_file():
            from scara_fault.mlp import check_npz_size

            check_npz_size(path)
            with np.load(path, allow_pickle=False) as z:
                return z[key].item() if key in z else default
        meta = path.with_name("train.json")
        if path.suffix == ".zip" and meta.is_file():
            import json

            value = json.loads(meta.read_text()).get(key)
            return default if value is None else value
    except (OSError, ValueError, KeyError, TypeError, MemoryError):
        return default  # load_policy reports an unreadable file
    return default


def policy_history(spec: Any) -> int:
    """How many stacked observations (``history``) a policy file was trained on (1
    unless it records another number)."""
    try:
        return int(_training_record(spec, "history", 1))
    except (TypeError, ValueError):
        return 1


def policy_observation(spec: Any) -> ObservationKind:
    """The observation a policy file was trained on (``"diagnostic"`` unless it records
    another of :data:`scara_fault.layout.OBSERVATIONS`)."""
    value = _training_record(spec, "observation", "diagnostic")
    try:
        return check_observation(value)
    except ValueError:
        raise ValueError(f"{spec}: records observation = {value!r}, expected one of {list(OBSERVATIONS)}") from None


def policy_prior(spec: Any) -> str | None:
    """The prior a policy file was trained on top of (``"analytic"``:
    :class:`scara_fault.AnalyticOr` for a supervisor, :class:`scara_fault.AnalyticPlus`
    for a controller), or None."""
    prior = _training_record(spec, "prior", None)
    return None if prior is None else str(prior)


def policy_role(spec: Any) -> str | None:
    """The role a policy file records (a ``.npz`` export, or the ``train.json`` next to
    a ``.zip``), or None (baselines, objects, files without the record)."""
    role = _training_record(spec, "role", None)
    return None if role is None else str(role)


def _is_file_spec(spec: str) -> bool:
    return spec.endswith((".zip", ".npz")) or os.sep in spec


def policy_label(spec: Any) -> str:
    """The name a policy spec is reported under, without loading anything:
    ``runs/ppo-supervisor/policy.npz`` is ``ppo-supervisor (npz)``,
    ``pkg.mod:Policy`` is ``Policy``."""
    if not isinstance(spec, str):
        return getattr(spec, "name", None) or getattr(spec, "__name__", None) or type(spec).__name__
    spec = resolve_policy(spec)
    if spec.startswith(CALIBRATED + ":"):
        return f"{CALIBRATED} ({Path(spec.partition(':')[2]).stem})"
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

    spec = resolve_policy(spec)
    if spec.startswith(CALIBRATED + ":"):
        path = spec.partition(":")[2]
        if not Path(path).is_file():
            raise FileNotFoundError(f"policy {spec!r}: calibration file {path!r} does not exist")
        return
    if spec in BASELINES or spec.startswith("analytic-fixed"):
        if spec.startswith("analytic-fixed:"):
            _fixed_threshold(spec)
        elif spec.startswith("analytic-fixed") and spec != "analytic-fixed":
            raise ValueError(f"unknown policy {spec!r}: expected 'analytic-fixed' or 'analytic-fixed:<threshold>'")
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
        "a .zip (stable-baselines3) or .npz (scara-fault MLP/LSTM) model file, a packaged model "
        f"({', '.join(packaged_models())}) or 'module:attribute'"
    )


#: The fixed thresholds ``analytic-fixed:THR`` accepts (rad/s): the kernel's
#: ``fixed_threshold`` range.
FIXED_THRESHOLD_RANGE = (0.0, 1e6)


def _fixed_threshold(spec: str) -> float:
    """The threshold of ``analytic-fixed:THR``: a finite number in (0, 1e6]."""
    text = spec.partition(":")[2]
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"policy {spec!r}: the fixed threshold must be a number, got {text!r}") from None
    lo, hi = FIXED_THRESHOLD_RANGE
    if not (lo < value <= hi):  # also refuses NaN
        raise ValueError(f"policy {spec!r}: the fixed threshold {value} is out of range: must be in (0, {hi:g}] rad/s")
    return value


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
_PACKAGED = packaged_models()


def load_policy(
    spec: Any,
    role: str = "supervisor",
    env: Any = None,
    suite: str = "standard",
    *,
    vecnormalize: str | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> tuple[str, Any]:
    """Resolve a policy spec to ``(name, policy)``.

    ``spec`` may be an object with ``predict``, a callable ``fn(obs) -> actions``, a
    baseline name (``analytic-adaptive``, ``analytic-fixed`` or ``analytic-fixed:0.05``,
    ``noftc``, ``random``), a stable-baselines3 model file (``.zip``: PPO, A2C, DQN, SAC, TD3 or
    sb3-contrib's RecurrentPPO;
    needs the ``train`` extra) or ``"package.module:attribute"``.

    Loading runs code for two kinds of spec, which is why both must be named
    explicitly: ``module:attribute`` imports the module, and a ``.zip`` is unpickled
    by stable-baselines3 (cloudpickle). A ``vecnormalize.pkl`` next to a ``.zip`` is a
    pickle too: it is loaded only with ``vecnormalize="load"``, skipped with
    ``"ignore"``, and with the default ``None`` its presence is an error (a policy
    scored without the normalisation it was trained with scores nonsense). ``.npz``
    policies are loaded with ``allow_pickle=False`` and run no code.

    ``analytic-calibrated`` is the analytic FTC with thresholds calibrated on a suite's
    validation split (:mod:`scara_fault.calibration`): the packaged calibration fitted
    in ``env_kwargs`` (the benchmark passes its suite's; without it the spec must name
    a file, ``analytic-calibrated:FILE``, since a calibration holds only for the plant
    distribution it was fitted on).
    """
    if vecnormalize not in (None, *VECNORMALIZE_CHOICES):
        raise ValueError(f"vecnormalize = {vecnormalize!r}: expected None, 'load' or 'ignore'")
    if hasattr(spec, "predict"):
        return getattr(spec, "name", type(spec).__name__), spec
    if callable(spec):
        return getattr(spec, "__name__", "callable"), _Callable(spec, role)
    if not isinstance(spec, str):
        raise TypeError(f"policy must be a name, a path, a callable or have predict(), got {type(spec).__name__}")
    spec = resolve_policy(spec)
    if spec == "analytic-adaptive":
        return spec, AnalyticFTC(env, role=role, threshold="adaptive")
    if spec == CALIBRATED or spec.startswith(CALIBRATED + ":"):
        from scara_fault.calibration import find_calibration, load_calibration

        check_policy_spec(spec, role)
        if ":" in spec:
            cal = load_calibration(spec.partition(":")[2])
            if env_kwargs is not None and cal.env_kwargs != dict(env_kwargs):
                import warnings

                warnings.warn(
                    f"{spec}: fitted in the env {cal.env_kwargs}, run in {dict(env_kwargs)}; its promised "
                    f"false-alarm rate ({cal.promised_rate:.2%}) holds only where it was fitted",
                    stacklevel=2,
                )
        elif env_kwargs is None:
            raise ValueError(
                f"policy {spec!r} outside a suite needs a calibration file: 'analytic-calibrated:FILE' "
                "(scara-fault calibrate writes one)"
            )
        else:
            cal = find_calibration(env_kwargs, suite)
        return policy_label(spec), AnalyticFTC(env, role=role, threshold="calibrated", calibration=cal)
    if spec.startswith("analytic-fixed"):
        check_policy_spec(spec, role)
        thr = _fixed_threshold(spec) if ":" in spec else DEFAULT_FIXED_THRESHOLD.get(suite.partition("-v")[0], 0.2)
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
            from scara_fault.mlp import load_npz

            pol: Any = load_npz(path, role=role)
        else:
            pol = _load_sb3(path, vecnormalize)
        prior = policy_prior(spec)
        if prior is None:
            return label, pol
        try:
            return label, with_prior(pol, prior, role, env, name=label)
        except ValueError as exc:
            raise ValueError(f"{spec}: trained on prior {prior!r}: {exc}") from exc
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
        "a .zip (stable-baselines3) or .npz (scara-fault MLP/LSTM) model file, a packaged model "
        f"({', '.join(packaged_models())}) or 'module:attribute'"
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
        action, state = self.model.predict(
            obs.astype(np.float32), state=state, episode_start=episode_start, deterministic=deterministic
        )
        if getattr(self.model.action_space, "n", None) == 8:  # an isolator on isolator_action="joint_set"
            from scara_fault.env import JOINT_SETS

            action = JOINT_SETS[np.asarray(action)]
        return action, state


#: The SB3 algorithms a ``.zip`` may hold, by the module of its saved policy class
#: (read from the zip's JSON ``data`` entry, without unpickling anything).
_SB3_ALGOS = {
    "stable_baselines3.common.policies": ("stable_baselines3", ("PPO", "A2C")),
    "stable_baselines3.dqn.policies": ("stable_baselines3", ("DQN",)),
    "stable_baselines3.sac.policies": ("stable_baselines3", ("SAC",)),
    "stable_baselines3.td3.policies": ("stable_baselines3", ("TD3",)),
    "sb3_contrib.common.recurrent.policies": ("sb3_contrib", ("RecurrentPPO",)),
}


def _sb3_algos(path: Path) -> tuple[str, tuple[str, ...]]:
    import json
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            data = json.loads(z.read("data"))
        module = data["policy_class"]["__module__"]
    except (OSError, KeyError, TypeError, ValueError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path} is not a stable-baselines3 model file: {exc}") from None
    if module not in _SB3_ALGOS:
        raise ValueError(f"{path}: policy class from {module!r}; expected one of {sorted(_SB3_ALGOS)}")
    return _SB3_ALGOS[module]


def _load_sb3(path: Path, vecnormalize: str | None = None) -> Any:
    package, names = _sb3_algos(path)
    try:
        lib = importlib.import_module(package)
    except ImportError as exc:
        raise ImportError(f"loading {path} needs {package}: pip install 'scara-fault[train]'") from exc
    errors = []
    for name in names:
        try:
            model = getattr(lib, name).load(path, device="cpu")
            break
        except Exception as exc:  # noqa: BLE001 - try the next algorithm
            errors.append(f"{name}: {exc}")
    else:
        raise ValueError(f"{path} is not a {' or '.join(names)} model: {'; '.join(errors)}")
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
