"""A study's spec: its schema (generated in part from the kernel's config table), parsing
and checking, the digests of its inputs, and the per-episode draws."""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scara_fault._core import CONFIG_KINDS, FAULT_KIND_TABLE, FAULT_KINDS, FAULT_PROFILES, CoreEnv, fault_magnitude
from scara_fault.layout import SUPERVISING_ROLES, ObservationKind

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib  # type: ignore[import-not-found, unused-ignore]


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
    # Each policy's file says what it observes (policy_observation), as in the benchmark.
    "observation": "study.policies (each model file records its observation)",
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


@functools.cache
def kernel_build() -> str:
    """The kernel build: the sha256 of the native module's file ("unknown" where the
    module has no file), read once per process (the first call), so that a rebuild
    that replaces the file while a process runs does not change what that process
    records: the loaded module is the one it was started with."""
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
        # The C library's exp and log, not NumPy's: NumPy picks its implementation by the
        # CPU (an AVX-512 one rounds differently in ~5 % of draws), and a study's episodes
        # must not depend on the machine it runs on.
        if arg[1] <= arg[0]:
            return float(arg[0])
        return math.exp(float(rng.uniform(math.log(arg[0]), math.log(arg[1]))))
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


def _view_groups(policies: list[str]) -> dict[tuple[int, ObservationKind], list[int]]:
    """The policies' indices by what their files record they observe: the observation
    history and kind (the baselines read the newest diagnostic observation only:
    ``(1, "diagnostic")``)."""
    from scara_fault.registry import policy_history, policy_observation

    groups: dict[tuple[int, ObservationKind], list[int]] = {}
    for i, p in enumerate(policies):
        try:
            view = (policy_history(p), policy_observation(p))
        except (ValueError, TypeError, OSError) as exc:
            raise SpecError(f"study.policies[{i}] = {p!r} cannot be read: {exc}") from None
        groups.setdefault(view, []).append(i)
    return groups
