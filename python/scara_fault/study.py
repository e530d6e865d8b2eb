"""Domain-randomised fault studies: a TOML spec, chunked Parquet results, resume.

A study samples, per episode, the modelling uncertainty and the faults from the
distributions of its spec (seeded by the master seed and the episode index only),
runs every listed policy on the same episodes through the batched kernel, and writes
one row per (episode, policy) with every sampled parameter, the fault ground truth and
the benchmark metrics (``scara_fault.benchmark``).

Results go to ``OUT/chunks/chunk-NNNNNN.parquet``, each written to a temporary file
and renamed into place when complete, so a study killed at any point loses at most the
chunks in flight; running the same command again resumes, and a finished study
(``OUT/DONE``) recomputes nothing. ``backend="ray"`` runs chunks as Ray tasks (on a
local instance or, with ``address``, an existing cluster) and produces the same bytes.

The folder knows what it ran: ``study.json`` records the spec and every other input
that decides the rows (:func:`study_inputs`: each policy's content, the package version,
the kernel build), and a resume with any of them changed raises
:class:`StudyInputsChangedError` naming it. The folder verifies itself: each chunk
carries its identity (spec and inputs digests, index, episode range, rows) in its
Parquet metadata and page checksums, and its sha256 in the manifest
(``OUT/manifest.json``, written in full at a run's start and end, plus
``OUT/manifest.journal``, one line appended per committed chunk); ``study.json``,
``manifest.json`` and ``DONE`` are written atomically. :func:`verify_study` checks all
of it; :func:`run_study` moves whatever is wrong to ``OUT/quarantine/`` and recomputes
it, :func:`read_results` refuses an incomplete folder (:class:`StudyIntegrityError`).
A run holds an exclusive lock on the folder (:class:`StudyLockedError` for a second
one). A spec runs no code (:func:`code_in_spec`) unless ``run_study(...,
allow_code=True)`` (``--allow-code``) says so.

Spec (all sections optional except ``[study]``; a value is a constant or one of
``{uniform = [lo, hi]}``, ``{loguniform = [lo, hi]}``, ``{choice = [a, b, ...]}``)::

    [study]
    episodes = 100000        # > 0
    seed = 1                 # master seed, >= 0
    chunk_size = 2000        # episodes per committed chunk
    policies = ["analytic-adaptive", "noftc"]
    role = "supervisor"      # or "isolator"
    max_episode_steps = 500
    preset = "randomized"    # the base of every episode's env
    vecnormalize = "load"    # or "ignore": a .zip policy's vecnormalize.pkl (a pickle; needs --allow-code)

    [plant]                  # the true plant is drawn around the nominal
    mass_mismatch = {uniform = [0.0, 0.1]}
    length_mismatch = 0.02
    payload_max = {uniform = [0.0, 0.1]}

    [uncertainty]
    friction_viscous = 0.1
    friction_coulomb = 0.1
    disturbance = {loguniform = [0.01, 1.0]}
    noise_q = 1e-4
    noise_qd = {choice = [1e-3, 3e-3]}

    [faults]
    healthy_prob = 0.2
    kind = {choice = ["viscous", "coulomb", "actuator_gain"]}
    joint = {choice = [0, 1, 2]}                # an integer: uniform = [0, 2] includes both ends
    magnitude_scale = {uniform = [0.1, 2.0]}   # times the kind's mid-range magnitude
    onset = {uniform = [1.0, 3.0]}
    profile = "abrupt"

    [reference]
    random = true

    [env]                    # any other kernel option (scara_fault.CONFIG_TABLE), its range the kernel's
    threshold_safety = {uniform = [0.8, 1.2]}
    kp = [100.0, 100.0, 150.0]

The ``[env]`` section is generated from the kernel's config table: every option not
set by another section (``[study]`` holds ``role`` and ``preset``, ``[plant]`` and
``[uncertainty]`` the scenario box, ``[faults]`` the sampler's fault keys,
``[reference]`` the reference) is a key, typed by the table (a scalar option takes a
constant or a distribution, a list-valued one a constant) and range-checked by the
kernel itself when the spec is read, so an option added to the kernel is a study key
with no edit here. Drawn ``[env]`` values are columns of the results.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scara_fault._core import CONFIG_KINDS, FAULT_KIND_TABLE, FAULT_KINDS, FAULT_PROFILES, CoreEnv, fault_magnitude
from scara_fault.layout import SUPERVISING_ROLES

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib  # type: ignore[import-not-found, unused-ignore]

__all__ = [
    "SpecError",
    "StudyCheck",
    "StudyInputsChangedError",
    "StudyIntegrityError",
    "StudyLockedError",
    "StudySpec",
    "code_in_spec",
    "kernel_build",
    "load_spec",
    "packaged_specs",
    "parse_spec",
    "policy_digest",
    "read_results",
    "run_study",
    "study_inputs",
    "verify_study",
]


class SpecError(ValueError):
    """A malformed study spec; the message starts with the TOML key path."""


# section -> key -> (kind of value, check) ; kinds: "float", "int", "str", "bool"
_SCHEMA: dict[str, dict[str, tuple[str, Any]]] = {
    "study": {
        "name": ("str", None),
        "episodes": ("int", (1, 10**9)),
        "seed": ("int", (0, 2**32 - 1)),
        "chunk_size": ("int", (1, 1_000_000)),
        "policies": ("list[str]", None),
        "role": ("str", SUPERVISING_ROLES),
        "max_episode_steps": ("int", (1, 100_000)),
        "preset": ("str", ("randomized", "paper")),
        "num_envs": ("int", (1, 100_000)),
        "vecnormalize": ("str", ("load", "ignore")),
    },
    # The ranges of the keys with a kernel twin (ENV_OWNED) are the kernel's: checked by
    # building a kernel env with each value a key can take (_check_twins).
    "plant": {
        "mass_mismatch": ("float", None),
        "length_mismatch": ("float", None),
        "payload_max": ("float", None),
    },
    "uncertainty": {
        "friction_viscous": ("float", None),
        "friction_coulomb": ("float", None),
        "disturbance": ("float", None),
        "noise_q": ("float", None),
        "noise_qd": ("float", None),
    },
    "faults": {
        "healthy_prob": ("float", None),
        "kind": ("str", tuple(FAULT_KINDS)),
        "joint": ("int", (0, 2)),
        "magnitude_scale": ("float", None),
        "onset": ("float", None),
        "profile": ("str", tuple(FAULT_PROFILES)),
    },
    "reference": {"random": ("bool", None)},
}
#: The kernel options another section sets (so ``[env]`` refuses them), with where.
ENV_OWNED: dict[str, str] = {
    "role": "study.role",
    "preset": "study.preset",
    "mass_mismatch": "plant.mass_mismatch",
    "length_mismatch": "plant.length_mismatch",
    "payload": "plant.payload_max",
    "friction_viscous": "uncertainty.friction_viscous",
    "friction_coulomb": "uncertainty.friction_coulomb",
    "disturbance": "uncertainty.disturbance",
    "noise_q": "uncertainty.noise_q",
    "noise_qd": "uncertainty.noise_qd",
    "random_reference": "reference.random",
    # The study draws each episode's faults itself ([faults]) and passes them explicitly.
    "healthy_prob": "faults.healthy_prob",
    "fault_kinds": "faults.kind",
    "fault_profiles": "faults.profile",
    "magnitude_scale": "faults.magnitude_scale",
    "onset": "faults.onset",
    "max_faults": "faults (one fault per faulty episode)",
    "extra_fault_prob": "faults (one fault per faulty episode)",
}
#: Spec key -> its kernel option (the inverse of ENV_OWNED).
_TWINS: dict[str, str] = {v: k for k, v in ENV_OWNED.items() if "." in v and not v.startswith("study.")}


def _twin_value(kernel_key: str, x: Any) -> Any:
    """A spec value as its kernel option takes it."""
    if kernel_key == "payload":
        return (0.0, x)
    if kernel_key in ("magnitude_scale", "onset"):
        return (x, x)
    if kernel_key in ("fault_kinds", "fault_profiles"):
        return [x]
    return x


#: Kernel value types that take a distribution (the others take a constant).
_SCALAR_KINDS = ("float", "int", "bool", "str")
#: The ``[env]`` section's schema, generated from the kernel's config table.
_ENV_SCHEMA: dict[str, tuple[str, Any]] = {k: (kind, None) for k, kind in CONFIG_KINDS.items() if k not in ENV_OWNED}
_SCHEMA["env"] = _ENV_SCHEMA
_DISTS = ("uniform", "loguniform", "choice")
_WANT = {
    "vec3": "a float or 3 floats",
    "pair": "[low, high]",
    "kinds": "a list of fault kinds",
    "profiles": "a list of fault profiles",
}
_STUDY_DEFAULTS: dict[str, Any] = {
    "name": "study",
    "seed": 0,
    "chunk_size": 2000,
    "policies": ["analytic-adaptive", "noftc"],
    "role": "supervisor",
    "max_episode_steps": 500,
    "preset": "randomized",
    "num_envs": 512,
}
_DEFAULTS: dict[str, dict[str, Any]] = {
    "plant": {"mass_mismatch": 0.05, "length_mismatch": 0.02, "payload_max": 0.05},
    "uncertainty": {
        "friction_viscous": 0.1,
        "friction_coulomb": 0.1,
        "disturbance": 0.2,
        "noise_q": 1e-4,
        "noise_qd": 1e-3,
    },
    "faults": {
        "healthy_prob": 0.2,
        "kind": {"choice": ["viscous", "coulomb", "actuator_gain"]},
        "joint": {"choice": [0, 1, 2]},
        "magnitude_scale": {"uniform": [0.2, 2.0]},
        "onset": {"uniform": [1.0, 3.0]},
        "profile": "abrupt",
    },
    "reference": {"random": True},
}


def _type_ok(kind: str, v: Any) -> bool:
    if kind not in _SCALAR_KINDS + ("list[str]",):  # an [env] list value: the kernel checks its items
        return isinstance(v, (int, float, list)) and not isinstance(v, bool)
    if kind == "float":
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    if kind == "int":
        return isinstance(v, int) and not isinstance(v, bool)
    if kind == "str":
        return isinstance(v, str)
    if kind == "bool":
        return isinstance(v, bool)
    return False


def _check_scalar(path: str, kind: str, check: Any, v: Any) -> None:
    if not _type_ok(kind, v):
        want = _WANT.get(kind, f"a {kind}")
        raise SpecError(f"{path}: expected {want}, got {type(v).__name__} {v!r}")
    if isinstance(check, tuple) and len(check) == 2 and kind in ("float", "int") and not isinstance(check[0], str):
        lo, hi = check
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            rng = f"[{lo}, {hi if hi is not None else 'inf'}]"
            raise SpecError(f"{path}: {v!r} is out of range: must be in {rng}")
    elif isinstance(check, tuple) and check and isinstance(check[0], str) and v not in check:
        raise SpecError(f"{path}: {v!r} is not one of {list(check)}")


def _check_value(path: str, kind: str, check: Any, v: Any) -> None:
    if isinstance(v, dict) and kind not in _SCALAR_KINDS:
        raise SpecError(f"{path}: a {kind} option takes a constant, not a distribution")
    if isinstance(v, dict):
        if len(v) != 1 or next(iter(v)) not in _DISTS:
            raise SpecError(
                f"{path}: a distribution is one of {{uniform = [lo, hi]}}, {{loguniform = [lo, hi]}}, "
                f"{{choice = [...]}}; got keys {sorted(v)}"
            )
        ((dist, arg),) = v.items()
        p = f"{path}.{dist}"
        if not isinstance(arg, list) or not arg:
            raise SpecError(f"{p}: expected a non-empty list, got {arg!r}")
        if dist == "choice":
            for i, x in enumerate(arg):
                _check_scalar(f"{p}[{i}]", kind, check, x)
            return
        if kind not in ("float", "int"):
            raise SpecError(f"{p}: {dist} needs numbers; use choice for a {kind}")
        if kind == "int" and dist == "loguniform":
            raise SpecError(f"{p}: an integer takes {{uniform = [lo, hi]}} (both included) or {{choice = [...]}}")
        if len(arg) != 2:
            raise SpecError(f"{p}: expected [low, high], got {len(arg)} values")
        for i, x in enumerate(arg):
            _check_scalar(f"{p}[{i}]", kind, check, x)
        if arg[0] > arg[1]:
            raise SpecError(f"{p}: low = {arg[0]} must be <= high = {arg[1]}")
        if dist == "loguniform" and arg[0] <= 0:
            raise SpecError(f"{p}: loguniform needs low > 0, got {arg[0]}")
        return
    _check_scalar(path, kind, check, v)


@dataclass(frozen=True)
class StudySpec:
    """A validated study spec (``params`` holds every section with defaults filled)."""

    study: dict[str, Any]
    params: dict[str, dict[str, Any]] = field(hash=False)
    text: str = ""

    @property
    def digest(self) -> str:
        """A hash of the resolved spec: a results folder belongs to one digest."""
        blob = json.dumps({"study": self.study, "params": self.params}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    @property
    def chunks(self) -> int:
        return -(-self.study["episodes"] // self.study["chunk_size"])


def parse_spec(text: str, *, check_policies: bool = True) -> StudySpec:
    """Parse and validate a TOML spec; raises :class:`SpecError` naming the key path.

    Nothing is imported or unpickled: a ``module:attribute`` policy is checked for its
    form only, a model file for its existence (``check_policies=False`` skips that,
    for reading results whose model files have moved)."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"not valid TOML: {exc}") from None
    for section in raw:
        if section not in _SCHEMA:
            raise SpecError(f"{section}: unknown section; allowed: {list(_SCHEMA)}")
        if not isinstance(raw[section], dict):
            raise SpecError(f"{section}: expected a table")
    if "study" not in raw or "episodes" not in raw["study"]:
        raise SpecError("study.episodes: required (the number of episodes)")
    study = dict(_STUDY_DEFAULTS)
    params = {s: dict(v) for s, v in _DEFAULTS.items()}
    if raw.get("env"):  # only a spec with [env] options has the section (older digests stay)
        params["env"] = {}
    for section, table in raw.items():
        schema = _SCHEMA[section]
        for key, value in table.items():
            path = f"{section}.{key}"
            if section == "env" and key in ENV_OWNED:
                raise SpecError(f"{path}: set by {ENV_OWNED[key]}, not [env]")
            if key not in schema:
                raise SpecError(f"{path}: unknown key; allowed: {list(schema)}")
            kind, check = schema[key]
            if section == "study":
                if kind == "list[str]":
                    if not isinstance(value, list) or not value or not all(isinstance(x, str) for x in value):
                        raise SpecError(f"{path}: expected a non-empty list of policy names")
                else:
                    _check_scalar(path, kind, check, value)
                study[key] = value
            else:
                _check_value(path, kind, check, value)
                params[section][key] = value
    from scara_fault.registry import check_policy_spec, unique_labels

    for i, p in enumerate(study["policies"]):
        try:
            if p == "analytic-calibrated":
                raise ValueError(
                    "'analytic-calibrated' in a study needs its calibration file, 'analytic-calibrated:FILE' "
                    "(a calibration holds for the env configuration it was fitted in; scara-fault calibrate)"
                )
            if check_policies or not p.endswith((".zip", ".npz")):
                check_policy_spec(p, study["role"])
        except (ValueError, FileNotFoundError) as exc:
            raise SpecError(f"study.policies[{i}]: {exc}") from None
    try:
        unique_labels(study["policies"])
    except ValueError as exc:
        raise SpecError(f"study.policies: {exc}") from None
    chunks = -(-study["episodes"] // study["chunk_size"])
    if chunks > 100_000:
        raise SpecError(
            f"study.chunk_size: {study['episodes']} episodes in chunks of {study['chunk_size']} make {chunks} "
            "chunks; at most 100000 (raise chunk_size)"
        )
    if "env" in params:
        _check_env(study, params["env"])
    _check_twins(study, params)
    period = _period(study["preset"], study["role"], params.get("env"))
    horizon = study["max_episode_steps"] * period
    latest = _upper(params["faults"]["onset"])
    if latest >= horizon:
        raise SpecError(
            f"faults.onset: onsets up to {latest} s but episodes end at {horizon:g} s "
            f"(study.max_episode_steps = {study['max_episode_steps']} steps of {period:g} s): "
            "a fault after the end would be counted as a missed fault"
        )
    return StudySpec(study, params, text)


def code_in_spec(spec: StudySpec) -> list[str]:
    """What in ``spec`` would run code when the study runs (one sentence each, naming
    the key): ``module:attribute`` policies (imported), ``.zip`` models (unpickled by
    stable-baselines3) and ``vecnormalize = "load"`` (a pickle)."""
    from scara_fault.registry import is_baseline, resolve_policy

    found = []
    for i, p in enumerate(spec.study["policies"]):
        p = resolve_policy(p)
        if is_baseline(p) or p == "analytic-fixed" or p.endswith(".npz"):
            continue
        what = "a stable-baselines3 .zip is unpickled" if p.endswith(".zip") else "its module is imported"
        found.append(f"study.policies[{i}] = {p!r} runs code ({what})")
    if spec.study.get("vecnormalize") == "load":
        found.append('study.vecnormalize = "load" unpickles vecnormalize.pkl')
    return found


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def policy_digest(spec: str, vecnormalize: str | None = None) -> str:
    """The content a policy spec stands for, as a digest: a baseline's name (its
    behaviour is the package's and the kernel's), a model file's bytes (a ``.zip``
    with the ``train.json`` and, when loaded, the ``vecnormalize.pkl`` next to it: its
    history, prior and normalisation), a module's source file."""
    from scara_fault.registry import CALIBRATED, is_baseline, resolve_policy

    spec = resolve_policy(spec)
    if spec.startswith(CALIBRATED + ":"):  # the calibration's content decides the rule
        return f"calibration:{_file_sha256(Path(spec.partition(':')[2]))}"
    if is_baseline(spec) or spec == "analytic-fixed":
        return f"baseline:{spec}"
    if spec.endswith((".zip", ".npz")) or os.sep in spec:
        path = Path(spec)
        parts = [f"{path.suffix[1:]}:{_file_sha256(path)}"]
        if path.suffix == ".zip":
            for side, used in (("train.json", True), ("vecnormalize.pkl", vecnormalize == "load")):
                if used and path.with_name(side).is_file():
                    parts.append(f"{side}:{_file_sha256(path.with_name(side))}")
        return "+".join(parts)
    import importlib.util

    module = spec.partition(":")[0]
    try:
        found = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        found = None
    origin = getattr(found, "origin", None)
    if origin and Path(origin).is_file():
        return f"module:{_file_sha256(Path(origin))}"
    return f"module:{module}"


def kernel_build() -> str:
    """The kernel build: the sha256 of the native module's file ("unknown" where the
    module has no file)."""
    from scara_fault import _core

    core = Path(_core.__file__) if getattr(_core, "__file__", None) else None
    return _file_sha256(core) if core is not None and core.is_file() else "unknown"


def study_inputs(spec: StudySpec) -> dict[str, Any]:
    """Everything besides the spec that decides a study's rows: each policy's content
    (:func:`policy_digest`), the package version and the kernel build
    (:func:`kernel_build`). A resume with any of them changed is refused."""
    import scara_fault

    return {
        "package": scara_fault.__version__,
        "kernel": kernel_build(),
        "policies": {p: policy_digest(p, spec.study.get("vecnormalize")) for p in spec.study["policies"]},
    }


def _inputs_digest(inputs: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:16]


def _changed_inputs(was: dict[str, Any], now: dict[str, Any]) -> list[str]:
    """What differs between two :func:`study_inputs`, one phrase each."""
    changed = []
    if was.get("package") != now["package"]:
        changed.append(f"the scara-fault version ({was.get('package')} -> {now['package']})")
    if was.get("kernel") != now["kernel"]:
        changed.append(f"the kernel build (native module sha256 {str(was.get('kernel'))[:12]} -> {now['kernel'][:12]})")
    recorded = was.get("policies")
    old: dict[str, Any] = recorded if isinstance(recorded, dict) else {}
    for p, d in now["policies"].items():
        if old.get(p) != d:
            changed.append(f"the content of policy {p!r} ({str(old.get(p))[:20]} -> {d[:20]})")
    return changed


def _candidates(v: Any) -> list[Any]:
    """The values a spec value can take that decide whether the kernel accepts it: a
    constant, a range's two ends, every choice."""
    if not isinstance(v, dict):
        return [v]
    ((_, arg),) = v.items()
    return list(arg)


def _check_env(study: dict[str, Any], env: dict[str, Any]) -> None:
    """The kernel's own checks of the ``[env]`` options (one home for every range): each
    value an option can take, with the others at their first, builds a kernel env."""
    base = {k: _candidates(v)[0] for k, v in env.items()}
    for key, v in env.items():
        for x in _candidates(v):
            try:
                CoreEnv(role=study["role"], preset=study["preset"], **{**base, key: x})
            except (ValueError, TypeError) as exc:
                raise SpecError(f"env.{key}: {exc}") from None


def _check_twins(study: dict[str, Any], params: dict[str, dict[str, Any]]) -> None:
    """The kernel's checks of the keys with a kernel option (``plant``, ``uncertainty``,
    ``faults.healthy_prob``...): each value a key can take, then the plant box at every
    range's upper end together (the end-stop clearance depends on them jointly)."""
    env = {k: _candidates(v)[0] for k, v in params.get("env", {}).items()}
    corner = {}
    for section in ("plant", "uncertainty", "faults", "reference"):
        for key, v in params[section].items():
            twin = _TWINS.get(f"{section}.{key}")
            if twin is None:
                continue
            for x in _candidates(v):
                try:
                    CoreEnv(role=study["role"], preset=study["preset"], **{**env, twin: _twin_value(twin, x)})
                except (ValueError, TypeError) as exc:
                    raise SpecError(f"{section}.{key}: {exc}") from None
            if section in ("plant", "uncertainty"):
                corner[twin] = _twin_value(twin, _upper(v))
    try:
        CoreEnv(role=study["role"], preset=study["preset"], **{**env, **corner})
    except (ValueError, TypeError) as exc:
        raise SpecError(f"plant/uncertainty (every range at its upper end): {exc}") from None


def _period(preset: str, role: str, env: dict[str, Any] | None = None) -> float:
    """Seconds per env step of the kernel's preset: with ``[env]`` options, the shortest
    over the values ``dt`` and ``frame_skip`` can take (the episodes' shortest horizon)."""
    env = env or {}
    first = {k: _candidates(v)[0] for k, v in env.items()}
    periods = []
    for dt in _candidates(env["dt"]) if "dt" in env else [None]:
        for fs in _candidates(env["frame_skip"]) if "frame_skip" in env else [None]:
            kw = {**first, **({"dt": dt} if dt is not None else {}), **({"frame_skip": fs} if fs is not None else {})}
            periods.append(float(CoreEnv(role=role, preset=preset, **kw).period))
    return min(periods)


def _upper(v: Any) -> float:
    """The largest value a spec value can take."""
    if not isinstance(v, dict):
        return float(v)
    ((_, arg),) = v.items()
    return float(max(arg))


def packaged_specs() -> dict[str, Path]:
    """The example specs shipped in the wheel (``scara_fault/studies/*.toml``), by name."""
    from importlib.resources import files

    root = files("scara_fault") / "studies"
    return {p.name[: -len(".toml")]: Path(str(p)) for p in root.iterdir() if p.name.endswith(".toml")}


def load_spec(path: str | Path) -> StudySpec:
    """Read and validate a spec file; a bare name (``small``, ``mass_mismatch``) that is
    not a file names one of :func:`packaged_specs`."""
    path = Path(path)
    if not path.is_file():
        shipped = packaged_specs()
        if str(path) in shipped:
            path = shipped[str(path)]
        else:
            raise FileNotFoundError(
                f"study spec {str(path)!r} does not exist (nor is it a packaged example: {sorted(shipped)})"
            )
    return parse_spec(path.read_text())


def _draw(rng: np.random.Generator, v: Any, integer: bool = False) -> Any:
    """One draw of a spec value; for an integer key ``uniform = [lo, hi]`` includes both ends."""
    if not isinstance(v, dict):
        return v
    ((dist, arg),) = v.items()
    if dist == "uniform" and integer:
        return int(rng.integers(arg[0], arg[1] + 1))
    if dist == "uniform":
        return float(rng.uniform(arg[0], arg[1])) if arg[1] > arg[0] else float(arg[0])
    if dist == "loguniform":
        return float(np.exp(rng.uniform(np.log(arg[0]), np.log(arg[1])))) if arg[1] > arg[0] else float(arg[0])
    x = arg[int(rng.integers(0, len(arg)))]
    return x


def sample_episode(spec: StudySpec, index: int) -> dict[str, Any]:
    """The episode ``index`` of a study: its seed, env kwargs, faults and parameters."""
    rng = np.random.default_rng([spec.study["seed"], index])
    p = spec.params
    row: dict[str, Any] = {"episode": index, "episode_seed": int(rng.integers(0, 2**63 - 1))}
    for section in ("plant", "uncertainty"):
        for key in sorted(p[section]):
            row[key] = float(_draw(rng, p[section][key]))
    row["random_reference"] = bool(_draw(rng, p["reference"]["random"]))
    f = p["faults"]
    healthy = bool(rng.random() < float(_draw(rng, f["healthy_prob"])))
    kind, joint = str(_draw(rng, f["kind"])), int(_draw(rng, f["joint"], integer=True))
    scale, onset, profile = (
        float(_draw(rng, f["magnitude_scale"])),
        float(_draw(rng, f["onset"])),
        str(_draw(rng, f["profile"])),
    )
    lo, hi = FAULT_KIND_TABLE[kind]["sample"]
    negative = bool(FAULT_KIND_TABLE[kind]["signed"] and rng.random() < 0.5)
    magnitude = fault_magnitude(kind, 0.5 * (lo + hi), scale, negative)
    row.update(
        healthy=healthy,
        fault_kind="" if healthy else kind,
        fault_joint=-1 if healthy else joint,
        magnitude_scale=float("nan") if healthy else scale,
        fault_magnitude=float("nan") if healthy else magnitude,
        fault_onset_spec=float("nan") if healthy else onset,
        fault_profile="" if healthy else profile,
    )
    # The drawn scenario box as kernel options, through the one spec-key -> option map.
    env: dict[str, Any] = {"preset": spec.study["preset"], "role": spec.study["role"]}
    for section in ("plant", "uncertainty"):
        for key in p[section]:
            twin = _TWINS[f"{section}.{key}"]
            env[twin] = _twin_value(twin, row[key])
    env["random_reference"] = row["random_reference"]
    # [env] options last, so that a spec without them draws exactly what it always drew.
    for key in sorted(p.get("env", {})):
        vkind = CONFIG_KINDS[key]
        value = _draw(rng, p["env"][key], integer=vkind == "int")
        env[key] = value
        if vkind in _SCALAR_KINDS:
            row[key] = float(value) if vkind == "float" else value
    faults = (
        [] if healthy else [{"kind": kind, "joint": joint, "magnitude": magnitude, "onset": onset, "profile": profile}]
    )
    return {"row": row, "env": env, "faults": faults}


def _history_groups(policies: list[str]) -> dict[int, list[int]]:
    """The policies' indices by the observation history their files record (the
    baselines read the newest observation only: history 1)."""
    from scara_fault.registry import policy_history

    groups: dict[int, list[int]] = {}
    for i, p in enumerate(policies):
        groups.setdefault(policy_history(p), []).append(i)
    return groups


def run_chunk(spec: StudySpec, chunk: int, num_threads: int | None = None) -> list[dict[str, Any]]:
    """All rows of chunk ``chunk`` (deterministic: the same wherever it runs). Each
    policy runs in an env with the observation history its file records (as the
    benchmark does), the policies of one history together."""
    from scara_fault.registry import load_policy
    from scara_fault.rollout import rollout_policies
    from scara_fault.vector import ScaraFaultVectorEnv

    s = spec.study
    first = chunk * s["chunk_size"]
    eps = [sample_episode(spec, i) for i in range(first, min(first + s["chunk_size"], s["episodes"]))]
    # As few batches as num_envs allows, of equal size (no sub-env runs a padding episode).
    batches = -(-len(eps) // s["num_envs"])
    n = max(1, -(-len(eps) // batches))
    # Rows policy by policy, each in episode order; the policies of a batch run
    # together (the kernel's baselines share each episode while they agree).
    per_policy: list[list[dict[str, Any]]] = [[] for _ in s["policies"]]
    for history, members in sorted(_history_groups(s["policies"]).items()):
        env = ScaraFaultVectorEnv(
            num_envs=n,
            role=s["role"],
            preset=s["preset"],
            max_episode_steps=s["max_episode_steps"],
            autoreset_mode="disabled",
            ground_truth=True,
            num_threads=num_threads,
            history=history,
        )
        try:
            pols = [load_policy(s["policies"][i], s["role"], env, vecnormalize=s.get("vecnormalize")) for i in members]
            for start in range(0, len(eps), n):
                batch = eps[start : start + n]
                results = rollout_policies(
                    env,
                    pols,
                    [e["row"]["episode_seed"] for e in batch],
                    [e["faults"] for e in batch],
                    s["max_episode_steps"],
                    configs=[e["env"] for e in batch],
                    record_plant=True,
                )
                for i, (pname, _), res in zip(members, pols, results, strict=True):
                    for e, r in zip(batch, res, strict=True):
                        r.pop("healthy")
                        per_policy[i].append({**e["row"], "policy": pname, **r})
        finally:
            env.close()
    return [r for rows_of in per_policy for r in rows_of]


# ---------------------------------------------------------------------------------
# The results folder: atomic files, a lock, and chunks that can be verified.
# ---------------------------------------------------------------------------------

_FORMAT = 3
_META_KEY = b"scara_fault.chunk"
_JOURNAL = "manifest.journal"
#: The columns every chunk has, with their Arrow types (the rest are recorded in
#: ``study.json`` from the first chunk and compared exactly).
_REQUIRED_COLUMNS = {"episode": "int64", "policy": "string", "healthy": "bool", "outcome": "string", "score": "double"}
_ENTRY_KEYS = {"digest": str, "chunk": int, "first": int, "stop": int, "rows": int, "sha256": str, "bytes": int}


class StudyIntegrityError(ValueError):
    """A study folder that is incomplete or inconsistent; ``problems`` lists why."""

    def __init__(self, out: Path, problems: list[str]) -> None:
        self.problems = problems
        shown = "; ".join(problems[:5]) + (f"; and {len(problems) - 5} more" if len(problems) > 5 else "")
        super().__init__(f"{out}: {shown}")


class StudyLockedError(RuntimeError):
    """Another run holds the results folder."""


class StudyInputsChangedError(ValueError):
    """A resume whose policies, package version or kernel build differ from the ones
    the folder's chunks were computed with; ``changed`` names each."""

    def __init__(self, out: Path, changed: list[str]) -> None:
        self.changed = changed
        super().__init__(
            f"{out} was computed with other inputs: {'; '.join(changed)} changed since the study started. "
            "Its rows would mix two models or two kernels: restore the original, or use another --out"
        )


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _file_mode() -> int:
    """The mode ``open()`` would give a new file under the current umask (``mkstemp``
    always makes 0600, which locks a group out of a shared results folder)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def _atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a reader sees the old file or the whole new one."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}-", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            os.fchmod(fh.fileno(), _file_mode())
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _chunk_range(spec: StudySpec, chunk: int) -> tuple[int, int]:
    first = chunk * spec.study["chunk_size"]
    return first, min(first + spec.study["chunk_size"], spec.study["episodes"])


def _chunk_name(chunk: int) -> str:
    return f"chunk-{chunk:06d}.parquet"


def _schema_list(schema: Any) -> list[list[str]]:
    return [[f.name, str(f.type)] for f in schema]


def _write_chunk(
    out: Path, spec: StudySpec, chunk: int, rows: list[dict[str, Any]], inputs: str
) -> tuple[dict[str, Any], list[list[str]]]:
    """Commit one chunk (Parquet with page checksums and its identity in the metadata,
    its manifest entry appended to the journal); returns the entry and the schema."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    first, stop = _chunk_range(spec, chunk)
    where = {"chunk": chunk, "first": first, "stop": stop, "rows": len(rows)}
    ident = {"digest": spec.digest, "inputs": inputs, **where}
    table = pa.Table.from_pylist(rows)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), _META_KEY: json.dumps(ident).encode()})
    chunks = out / "chunks"
    fd, tmp = tempfile.mkstemp(prefix=f".chunk-{chunk:06d}-", suffix=".tmp", dir=chunks)
    os.close(fd)
    try:
        os.chmod(tmp, _file_mode())
        pq.write_table(table, tmp, write_page_checksum=True)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        entry = {"digest": spec.digest, **where, "sha256": _file_sha256(Path(tmp)), "bytes": os.path.getsize(tmp)}
        # The entry is journalled before the chunk takes its name: a kill in between
        # leaves an entry without its file (the chunk is recomputed, to the same bytes),
        # never a file without its entry (which would be set aside as unverifiable).
        _append_journal(out, entry)
        os.replace(tmp, chunks / _chunk_name(chunk))
        _fsync_dir(chunks)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return entry, _schema_list(table.schema)


def _read_json(path: Path) -> tuple[dict[str, Any] | None, str | None]:
    """``(content, None)``, or ``(None, why)`` when the file is absent or unreadable."""
    if not path.exists():
        return None, f"{path.name} is missing"
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        return None, f"{path.name} is unreadable ({exc.__class__.__name__}: {exc})"
    if not isinstance(data, dict):
        return None, f"{path.name} is not a JSON object"
    return data, None


def _entry_ok(entry: Any) -> bool:
    """A manifest entry with every key of its type (a hand-edited one is ignored, and
    its chunk then has no entry, rather than crashing the resume)."""
    return isinstance(entry, dict) and all(
        isinstance(entry.get(k), t) and not isinstance(entry.get(k), bool) for k, t in _ENTRY_KEYS.items()
    )


def _manifest_entries(out: Path, spec: StudySpec) -> tuple[dict[int, dict[str, Any]], list[str], bool]:
    """The manifest's entries (``manifest.json``, then the journal of chunks committed
    since it was written, a later line winning), what was wrong with them, and whether
    any manifest file exists."""
    entries: dict[int, dict[str, Any]] = {}
    problems: list[str] = []
    manifest, _ = _read_json(out / "manifest.json")
    present = manifest is not None
    if manifest is not None and manifest.get("digest") == spec.digest and isinstance(manifest.get("chunks"), dict):
        for key, entry in manifest["chunks"].items():
            if _entry_ok(entry) and str(entry["chunk"]) == key and entry["digest"] == spec.digest:
                entries[entry["chunk"]] = entry
            else:
                problems.append(f"manifest.json's entry {key!r} is malformed (ignored)")
    journal = out / _JOURNAL
    if journal.is_file():
        present = True
        lines = journal.read_bytes().split(b"\n")
        for k, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                entry = json.loads(line)
            except (UnicodeDecodeError, json.JSONDecodeError):
                entry = None
            if _entry_ok(entry) and entry["digest"] == spec.digest:
                entries[entry["chunk"]] = entry
            elif k < len(lines) - 1 or line.endswith(b"}"):  # a torn last line is a kill mid-append
                problems.append(f"{_JOURNAL} line {k + 1} is malformed (ignored)")
    return entries, problems, present


def _check_chunk(
    spec: StudySpec,
    path: Path,
    chunk: int,
    entry: dict[str, Any] | None,
    inputs: str | None,
    schema: list[list[str]] | None,
) -> tuple[str | None, str]:
    """``(None, sha256)`` when ``path`` is exactly chunk ``chunk`` of ``spec``, else
    ``(why, digest_seen)``. The manifest entry's checksum must match, and the content
    is checked too: identity (spec and inputs digests), row count, the episode range
    once per policy label, the columns and their types."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from scara_fault.registry import unique_labels

    name = path.name
    if path.is_symlink():
        return f"{name} is a symbolic link (a study's chunks are its own files)", ""
    if not path.is_file():
        return f"{name} is missing", ""
    size = path.stat().st_size
    if size == 0:
        return f"{name} is empty", ""
    digest = _file_sha256(path)
    if entry is not None and (entry.get("sha256") != digest or entry.get("bytes") != size):
        return f"{name} does not match its checksum in the manifest (changed or damaged)", ""
    try:
        file_schema = pq.read_schema(path)
        meta = file_schema.metadata or {}
        ident = json.loads(meta[_META_KEY]) if _META_KEY in meta else None
    except (OSError, pa.ArrowException, ValueError) as exc:
        return f"{name} is not a readable Parquet file ({exc})", ""
    if not isinstance(ident, dict):
        return f"{name} carries no chunk identity (written by an older version or another program)", ""
    seen = str(ident.get("digest", ""))
    if seen != spec.digest:
        return f"{name} belongs to another study (digest {seen})", seen
    if inputs is not None and ident.get("inputs") != inputs:
        return f"{name} was computed with other policies or another kernel (inputs {ident.get('inputs')})", seen
    first, stop = _chunk_range(spec, chunk)
    labels = unique_labels(spec.study["policies"])
    want = {"chunk": chunk, "first": first, "stop": stop, "rows": (stop - first) * len(labels)}
    got = {k: ident.get(k) for k in want}
    if got != want:
        return f"{name} holds {got}, expected {want} (a copied or swapped chunk)", seen
    columns = dict(_schema_list(file_schema))
    for col, typ in _REQUIRED_COLUMNS.items():
        if columns.get(col) != typ:
            return f"{name} has no {col} column of type {typ} (got {columns.get(col)})", seen
    if schema is not None and _schema_list(file_schema) != schema:
        return f"{name}'s columns differ from the study's (recorded in study.json)", seen
    try:
        table = pq.read_table(path, columns=["episode", "policy"], page_checksum_verification=True)
    except (OSError, pa.ArrowException, ValueError) as exc:
        return f"{name} is damaged ({exc})", seen
    episodes = np.asarray(table.column("episode").to_numpy())
    pairs = set(zip(episodes.tolist(), table.column("policy").to_pylist(), strict=True))
    expected = {(e, p) for e in range(first, stop) for p in labels}
    if table.num_rows != want["rows"] or pairs != expected:
        return f"{name} does not hold episodes {first}..{stop - 1} once per policy ({', '.join(labels)})", seen
    if entry is None:  # well-formed, but an edited value would pass every check above
        return f"{name} has no entry in the manifest, so its content cannot be verified", seen
    return None, digest


@dataclass
class StudyCheck:
    """What :func:`verify_study` found in a results folder."""

    good: dict[int, dict[str, Any]]
    """The verified chunks and their manifest entries."""
    problems: list[str]
    """Every missing, damaged or foreign file, one sentence each."""
    bad: list[Path]
    """Files that are there but wrong (damaged, foreign, copied, unexpected)."""
    missing: list[int]
    """Chunks with no file at all."""
    foreign: set[str]
    """Digests of other studies seen in chunk metadata."""

    @property
    def complete(self) -> bool:
        return not self.problems


def _check_chunks_folder(out: Path) -> None:
    chunks = out / "chunks"
    if chunks.is_symlink():
        raise ValueError(
            f"{chunks} is a symbolic link (to {os.readlink(chunks)}); a study folder's chunks/ must be its own "
            "folder, or a run here would quarantine and overwrite another study's chunks"
        )


def verify_study(out: str | Path, spec: StudySpec | None = None) -> StudyCheck:
    """Check every chunk of a results folder against ``spec`` (default: the spec
    recorded in ``study.json``) without changing anything: each chunk needs a manifest
    entry whose checksum matches, the identity of this spec and of the inputs recorded
    in ``study.json``, its episodes once per policy, and the study's columns."""
    out = Path(out)
    _check_chunks_folder(out)
    meta, why = _read_json(out / "study.json")
    if spec is None:
        if meta is None or not isinstance(meta.get("spec"), str):
            raise StudyIntegrityError(out, [why or "study.json has no spec"])
        spec = parse_spec(meta["spec"], check_policies=False)
    own: dict[str, Any] = meta if meta is not None and meta.get("digest") == spec.digest else {}
    inputs = own.get("inputs_digest") if isinstance(own.get("inputs_digest"), str) else None
    schema = own.get("schema") if isinstance(own.get("schema"), list) else None
    entries, manifest_problems, present = _manifest_entries(out, spec)
    check = StudyCheck({}, list(manifest_problems), [], [], set())
    expected = {_chunk_name(c) for c in range(spec.chunks)}
    files = sorted((out / "chunks").glob("chunk-*.parquet")) if (out / "chunks").is_dir() else []
    if files and not present:
        check.problems.append("manifest.json is missing although chunks exist: no chunk can be verified")
    for c in range(spec.chunks):
        path = out / "chunks" / _chunk_name(c)
        why_c, seen = _check_chunk(spec, path, c, entries.get(c), inputs, schema)
        if why_c is None:
            check.good[c] = entries[c]
            continue
        check.problems.append(why_c)
        if path.exists() or path.is_symlink():
            check.bad.append(path)
            if seen and seen != spec.digest:
                check.foreign.add(seen)
        else:
            check.missing.append(c)
    for path in files:
        if path.name not in expected:
            check.problems.append(f"{path.name} is not a chunk of this study (it has {spec.chunks})")
            check.bad.append(path)
    return check


class _Folder:
    """A results folder held by this process: an exclusive lock (``.lock``, via the
    ``filelock`` package) for as long as the run lasts, so that a second run refuses
    instead of touching the first one's files."""

    def __init__(self, out: Path) -> None:
        from filelock import FileLock, Timeout

        self.out = out
        self._lock = FileLock(str(out / ".lock"))
        try:
            self._lock.acquire(timeout=0)
        except Timeout:
            owner, _ = _read_json(out / ".owner.json")
            who = f" (pid {owner.get('pid')} on {owner.get('host')}, since {owner.get('since')})" if owner else ""
            raise StudyLockedError(
                f"{out} is in use by another scara-fault run{who}; wait for it to finish or use another --out"
            ) from None
        import socket

        _atomic_write(
            out / ".owner.json",
            json.dumps(
                {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%d %H:%M:%S")}
            ).encode(),
        )

    def release(self) -> None:
        try:
            (self.out / ".owner.json").unlink()
        except OSError:
            pass
        self._lock.release()


def _check_out(out: str | Path) -> Path:
    if not isinstance(out, (str, os.PathLike)) or not str(out).strip():
        raise ValueError(f"out = {out!r}: expected a folder path (not empty)")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out = {str(out)!r} is a file; expected a folder (new or a study's results)")
    return out


def _quarantine(out: Path, paths: list[Path]) -> list[str]:
    """Move damaged or foreign files to ``OUT/quarantine/`` (nothing is deleted)."""
    moved: list[str] = []
    if not paths:
        return moved
    q = out / "quarantine"
    q.mkdir(exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for p in paths:
        target = q / f"{p.name}.{stamp}"
        k = 1
        while target.exists():
            target = q / f"{p.name}.{stamp}.{k}"
            k += 1
        os.replace(p, target)
        moved.append(f"{p.name} -> quarantine/{target.name}")
    return moved


def _clean_temporaries(out: Path) -> list[str]:
    """Remove what a killed run left behind (ours: the lock is held): the temporary
    files of the atomic writes of study.json, the manifest, DONE, .owner.json and the
    chunks."""
    removed = []
    for name in ("study.json", "manifest.json", "DONE", ".owner.json"):
        for stale in out.glob(f".{name}-*.tmp"):  # _atomic_write's temporary names
            stale.unlink()
            removed.append(stale.name)
    for stale in (out / "chunks").glob(".chunk-*.tmp"):
        stale.unlink()
        removed.append(f"chunks/{stale.name}")
    return removed


def _prepare(
    spec: StudySpec, out: Path, inputs: dict[str, Any]
) -> tuple[list[int], dict[int, dict[str, Any]], list[str], dict[str, Any]]:
    """Under the lock: adopt or create the folder, verify what is there, set aside what
    is wrong. Returns the chunks to compute, the verified manifest, what was repaired
    and the folder's study.json."""
    _check_chunks_folder(out)
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    notes: list[str] = []
    meta, why = _read_json(out / "study.json")
    if meta is not None and meta.get("digest") != spec.digest:
        raise ValueError(
            f"{out} holds a different study (digest {meta.get('digest')}, this spec {spec.digest}); use another --out"
        )
    if meta is not None and meta.get("format") != _FORMAT:
        raise ValueError(
            f"{out} was written by study format {meta.get('format')} (this version writes {_FORMAT}, whose chunks "
            "carry the digest of their policies and kernel); rerun the study into another --out"
        )
    if meta is not None and isinstance(meta.get("inputs"), dict):
        changed = _changed_inputs(meta["inputs"], inputs)
        if changed:
            raise StudyInputsChangedError(out, changed)
    removed = _clean_temporaries(out)
    if removed:
        notes.append(f"removed {len(removed)} temporary file(s) of an interrupted run")
    digest = _inputs_digest(inputs)
    if meta is None or not isinstance(meta.get("inputs"), dict):
        check0 = verify_study(out, spec)
        if check0.foreign:
            raise ValueError(
                f"{out}: {why}, and its chunks belong to another study (digest {', '.join(sorted(check0.foreign))}, "
                f"this spec {spec.digest}); use another --out"
            )
        if meta is None and (check0.good or check0.bad):
            notes.append(f"{why}; rewritten from this spec (its chunks are verified against this run's inputs)")
        meta = {
            "format": _FORMAT,
            "digest": spec.digest,
            "chunks": spec.chunks,
            "episodes": spec.study["episodes"],
            "spec": spec.text,
            "inputs": inputs,
            "inputs_digest": digest,
        }
        _write_meta(out, meta)
    check = verify_study(out, spec)
    if check.bad:
        if (out / "DONE").exists():
            (out / "DONE").unlink()
        notes.extend(f"{p}; set aside and recomputed" for p in check.problems if not p.endswith("is missing"))
        notes.extend(f"moved {m}" for m in _quarantine(out, check.bad))
    elif check.problems and not check.missing:
        notes.extend(check.problems)
    missing = [c for c in range(spec.chunks) if c not in check.good]
    if (out / "DONE").exists() and missing:
        (out / "DONE").unlink()
        notes.append(f"DONE was present but {len(missing)} chunk(s) are missing; recomputing them")
    _write_manifest(out, spec, check.good)
    return missing, dict(check.good), notes, meta


def _write_meta(out: Path, meta: dict[str, Any]) -> None:
    _atomic_write(out / "study.json", (json.dumps(meta, indent=2) + "\n").encode())


def _write_manifest(out: Path, spec: StudySpec, entries: dict[int, dict[str, Any]]) -> None:
    """The compacted manifest (every verified entry), then an empty journal."""
    body = {"format": _FORMAT, "digest": spec.digest, "chunks": {str(c): entries[c] for c in sorted(entries)}}
    _atomic_write(out / "manifest.json", (json.dumps(body, indent=1) + "\n").encode())
    try:
        (out / _JOURNAL).unlink()
    except FileNotFoundError:
        pass


def _append_journal(out: Path, entry: dict[str, Any]) -> None:
    """One chunk's entry, appended and synced: constant cost per chunk, however many
    chunks the study has (the full manifest is written at the start and the end)."""
    line = (json.dumps(entry, separators=(",", ":")) + "\n").encode()
    fd = os.open(out / _JOURNAL, os.O_WRONLY | os.O_CREAT | os.O_APPEND, _file_mode())
    try:
        os.write(fd, line)
        os.fsync(fd)
    finally:
        os.close(fd)


def _preflight(spec: StudySpec, allow_code: bool) -> None:
    """Everything that can fail before the folder is claimed: code the spec would run
    without ``allow_code``, and every policy loaded once (a misspelt module, a damaged
    model file, a model for another role)."""
    code = code_in_spec(spec)
    if code and not allow_code:
        raise SpecError(
            "; ".join(code) + ". A spec may name baselines and .npz models, which run no code; to run this one, "
            "name it on the command line with --allow-code (run_study(..., allow_code=True))"
        )
    from scara_fault.registry import load_policy
    from scara_fault.vector import ScaraFaultVectorEnv

    s = spec.study
    for history, members in sorted(_history_groups(s["policies"]).items()):
        env = ScaraFaultVectorEnv(
            num_envs=1, role=s["role"], preset=s["preset"], autoreset_mode="disabled", history=history
        )
        try:
            obs, _ = env.reset(seed=0)
            for i in members:
                p = s["policies"][i]
                try:
                    _, pol = load_policy(p, s["role"], env, vecnormalize=s.get("vecnormalize"))
                    pol.predict(obs, deterministic=True)
                except (ValueError, TypeError, ImportError, OSError) as exc:
                    raise SpecError(f"study.policies[{i}] = {p!r} cannot be loaded: {exc}") from None
        finally:
            env.close()


def run_study(
    spec: StudySpec | str | Path,
    out: str | Path,
    *,
    backend: str = "local",
    address: str | None = None,
    progress: bool = True,
    num_threads: int | None = None,
    allow_code: bool = False,
) -> dict[str, Any]:
    """Run (or resume) a study into ``out``; returns a small status dict.

    Every start verifies the folder first (each chunk's checksum, identity, rows and
    episode range): missing chunks are computed, damaged, copied or foreign ones are
    moved to ``OUT/quarantine/`` and recomputed, and ``status["repaired"]`` says what
    was found. The folder is locked for the run: a second run on it raises
    :class:`StudyLockedError` and touches nothing. A resume whose policy files,
    package version or kernel build changed raises :class:`StudyInputsChangedError`.

    A spec's policies run no code unless ``allow_code`` is given: ``module:attribute``
    policies (imported), ``.zip`` models and ``vecnormalize = "load"`` (unpickled) are
    refused without it. Everything is checked, and every policy loaded once, before
    the folder is created or touched.
    """
    if not isinstance(spec, StudySpec):
        spec = load_spec(spec)
    if backend not in ("local", "ray"):
        raise ValueError(f"backend = {backend!r}: expected 'local' or 'ray'")
    out = _check_out(out)
    if backend == "ray":
        _ray_module()
    _preflight(spec, allow_code)
    inputs = study_inputs(spec)
    out.mkdir(parents=True, exist_ok=True)
    folder = _Folder(out)
    try:
        return _run_locked(spec, out, backend, address, progress, num_threads, inputs)
    finally:
        folder.release()


def _run_locked(
    spec: StudySpec,
    out: Path,
    backend: str,
    address: str | None,
    progress: bool,
    num_threads: int | None,
    inputs: dict[str, Any],
) -> dict[str, Any]:
    todo, entries, notes, meta = _prepare(spec, out, inputs)
    if not todo and (out / "DONE").exists():
        return {"status": "already complete", "chunks": spec.chunks, "computed": 0, "seconds": 0.0, "repaired": notes}
    bar = None
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(
            total=spec.study["episodes"],
            initial=sum(entries[c]["stop"] - entries[c]["first"] for c in entries),
            unit="episode",
            desc=spec.study["name"],
        )
    t0 = time.perf_counter()
    digest = str(meta["inputs_digest"])

    def commit(c: int, rows: list[dict[str, Any]]) -> None:
        entry, schema = _write_chunk(out, spec, c, rows, digest)
        if meta.get("schema") is None:
            meta["schema"] = schema
            _write_meta(out, meta)
        elif meta["schema"] != schema:  # pragma: no cover - the rows' types are fixed by the code
            raise StudyIntegrityError(out, [f"chunk {c}'s columns differ from the study's"])
        entries[c] = entry
        if bar is not None:
            first, stop = _chunk_range(spec, c)
            bar.update(stop - first)

    try:
        if backend == "local":
            for c in todo:
                commit(c, run_chunk(spec, c, num_threads))
        else:
            _run_ray(spec, todo, address, commit)
    finally:
        if bar is not None:
            bar.close()
    check = verify_study(out, spec)
    if not check.complete:  # pragma: no cover - only if the disk changed under the run
        raise StudyIntegrityError(out, check.problems)
    _write_manifest(out, spec, check.good)
    _atomic_write(out / "DONE", (json.dumps({"digest": spec.digest, "chunks": spec.chunks}) + "\n").encode())
    seconds = time.perf_counter() - t0
    return {"status": "complete", "chunks": spec.chunks, "computed": len(todo), "seconds": seconds, "repaired": notes}


def _ray_module() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise ImportError("the ray backend needs Ray: pip install 'scara-fault[ray]'") from exc
    return ray


def _probe_ray(address: str, timeout: float = 10.0) -> None:
    """Fail fast, naming the address, when nothing listens there (``ray.init`` would
    otherwise wait for minutes without a word)."""
    import socket

    if address in ("auto", "local") or address.startswith("ray://"):
        target = address[len("ray://") :] if address.startswith("ray://") else None
    else:
        target = address
    if target is None:
        return
    host, sep, port = target.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"address = {address!r}: expected HOST:PORT, ray://HOST:PORT or 'auto'")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise ConnectionError(f"cannot reach a Ray cluster at {address} within {timeout:.0f} s: {exc}") from None


def _run_ray(spec: StudySpec, todo: list[int], address: str | None, commit: Any) -> None:
    ray = _ray_module()
    started = not ray.is_initialized()
    if started:
        if address is not None:
            _probe_ray(address)
        ray.init(
            address=address,
            include_dashboard=False,
            log_to_driver=False,
            runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join(sys.path)}} if address is None else None,
        )
    try:
        task = ray.remote(num_cpus=1)(run_chunk)
        pending = {task.remote(spec, c, 1): c for c in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                c = pending.pop(ref)
                commit(c, ray.get(ref))
    finally:
        if started:
            ray.shutdown()


def read_results(out: str | Path, *, allow_incomplete: bool = False) -> Any:
    """All rows of a study folder as a pyarrow Table, sorted by (episode, policy).

    Every chunk is verified first (:func:`verify_study`); an incomplete or
    inconsistent folder raises :class:`StudyIntegrityError` listing what is wrong,
    unless ``allow_incomplete=True``, which returns the verified chunks only (with a
    warning that says how many episodes are missing)."""
    import warnings

    import pyarrow as pa
    import pyarrow.parquet as pq

    out = Path(out)
    if not (out / "study.json").exists() and not (out / "chunks").is_dir():
        raise FileNotFoundError(f"{out} is not a study folder (no study.json, no chunks/)")
    check = verify_study(out)
    if not check.good:
        raise StudyIntegrityError(out, check.problems or ["no chunks"])
    if not check.complete:
        if not allow_incomplete:
            raise StudyIntegrityError(out, check.problems)
        warnings.warn(
            f"{out}: reading {len(check.good)} verified chunk(s) only: {'; '.join(check.problems[:3])}",
            stacklevel=2,
        )
    files = [out / "chunks" / _chunk_name(c) for c in sorted(check.good)]
    table = pa.concat_tables([pq.read_table(f) for f in files])
    table = table.replace_schema_metadata({k: v for k, v in (table.schema.metadata or {}).items() if k != _META_KEY})
    return table.sort_by([("episode", "ascending"), ("policy", "ascending")])
