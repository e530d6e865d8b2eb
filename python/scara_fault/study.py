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

The folder verifies itself: each chunk carries its identity (spec digest, index,
episode range, rows) in its Parquet metadata and page checksums, and its sha256 in
``OUT/manifest.json``; ``study.json``, ``manifest.json`` and ``DONE`` are written
atomically. :func:`verify_study` checks all of it; :func:`run_study` moves whatever is
wrong to ``OUT/quarantine/`` and recomputes it, :func:`read_results` refuses an
incomplete folder (:class:`StudyIntegrityError`). A run holds an exclusive lock on the
folder (:class:`StudyLockedError` for a second one).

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
    vecnormalize = "load"    # or "ignore": a .zip policy's vecnormalize.pkl (a pickle)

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

from scara_fault._core import FAULT_KIND_TABLE, FAULT_KINDS, FAULT_PROFILES, fault_magnitude

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib  # type: ignore[import-not-found, unused-ignore]

__all__ = [
    "SpecError",
    "StudyCheck",
    "StudyIntegrityError",
    "StudyLockedError",
    "StudySpec",
    "load_spec",
    "packaged_specs",
    "parse_spec",
    "read_results",
    "run_study",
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
        "role": ("str", ("supervisor", "isolator")),
        "max_episode_steps": ("int", (1, 100_000)),
        "preset": ("str", ("randomized", "paper")),
        "num_envs": ("int", (1, 100_000)),
        "vecnormalize": ("str", ("load", "ignore")),
    },
    "plant": {
        "mass_mismatch": ("float", (0.0, 0.5)),
        "length_mismatch": ("float", (0.0, 0.5)),
        "payload_max": ("float", (0.0, 10.0)),
    },
    "uncertainty": {
        "friction_viscous": ("float", (0.0, 100.0)),
        "friction_coulomb": ("float", (0.0, 100.0)),
        "disturbance": ("float", (0.0, 100.0)),
        "noise_q": ("float", (0.0, 1.0)),
        "noise_qd": ("float", (0.0, 10.0)),
    },
    "faults": {
        "healthy_prob": ("float", (0.0, 1.0)),
        "kind": ("str", tuple(FAULT_KINDS)),
        "joint": ("int", (0, 2)),
        "magnitude_scale": ("float", (0.0, 100.0)),
        "onset": ("float", (0.0, 1e6)),
        "profile": ("str", tuple(FAULT_PROFILES)),
    },
    "reference": {"random": ("bool", None)},
}
_DISTS = ("uniform", "loguniform", "choice")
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
        raise SpecError(f"{path}: expected a {kind}, got {type(v).__name__} {v!r}")
    if isinstance(check, tuple) and len(check) == 2 and kind in ("float", "int") and not isinstance(check[0], str):
        lo, hi = check
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            rng = f"[{lo}, {hi if hi is not None else 'inf'}]"
            raise SpecError(f"{path}: {v!r} is out of range: must be in {rng}")
    elif isinstance(check, tuple) and check and isinstance(check[0], str) and v not in check:
        raise SpecError(f"{path}: {v!r} is not one of {list(check)}")


def _check_value(path: str, kind: str, check: Any, v: Any) -> None:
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
    for section, table in raw.items():
        schema = _SCHEMA[section]
        for key, value in table.items():
            path = f"{section}.{key}"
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
    period = _period(study["preset"], study["role"])
    horizon = study["max_episode_steps"] * period
    latest = _upper(params["faults"]["onset"])
    if latest >= horizon:
        raise SpecError(
            f"faults.onset: onsets up to {latest} s but episodes end at {horizon:g} s "
            f"(study.max_episode_steps = {study['max_episode_steps']} steps of {period:g} s): "
            "a fault after the end would be counted as a missed fault"
        )
    return StudySpec(study, params, text)


def _period(preset: str, role: str) -> float:
    """Seconds per env step of the kernel's preset."""
    from scara_fault._core import CoreEnv

    return float(CoreEnv(role=role, preset=preset).period)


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
    env = {
        "preset": spec.study["preset"],
        "mass_mismatch": row["mass_mismatch"],
        "length_mismatch": row["length_mismatch"],
        "payload": (0.0, row["payload_max"]),
        "friction_viscous": row["friction_viscous"],
        "friction_coulomb": row["friction_coulomb"],
        "disturbance": row["disturbance"],
        "noise_q": row["noise_q"],
        "noise_qd": row["noise_qd"],
        "random_reference": row["random_reference"],
        "role": spec.study["role"],
    }
    faults = (
        [] if healthy else [{"kind": kind, "joint": joint, "magnitude": magnitude, "onset": onset, "profile": profile}]
    )
    return {"row": row, "env": env, "faults": faults}


def run_chunk(spec: StudySpec, chunk: int, num_threads: int | None = None) -> list[dict[str, Any]]:
    """All rows of chunk ``chunk`` (deterministic: the same wherever it runs)."""
    from scara_fault.registry import load_policy
    from scara_fault.rollout import rollout_policies
    from scara_fault.vector import ScaraFaultVectorEnv

    s = spec.study
    first = chunk * s["chunk_size"]
    eps = [sample_episode(spec, i) for i in range(first, min(first + s["chunk_size"], s["episodes"]))]
    # As few batches as num_envs allows, of equal size (no sub-env runs a padding episode).
    batches = -(-len(eps) // s["num_envs"])
    n = max(1, -(-len(eps) // batches))
    env = ScaraFaultVectorEnv(
        num_envs=n,
        role=s["role"],
        preset=s["preset"],
        max_episode_steps=s["max_episode_steps"],
        autoreset_mode="disabled",
        ground_truth=True,
        num_threads=num_threads,
    )
    try:
        pols = [load_policy(p, s["role"], env, vecnormalize=s.get("vecnormalize")) for p in s["policies"]]
        # Rows policy by policy, each in episode order; the policies of a batch run
        # together (the kernel's baselines share each episode while they agree).
        per_policy: list[list[dict[str, Any]]] = [[] for _ in pols]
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
            for rows_of, (pname, _), res in zip(per_policy, pols, results, strict=True):
                for e, r in zip(batch, res, strict=True):
                    r.pop("healthy")
                    rows_of.append({**e["row"], "policy": pname, **r})
    finally:
        env.close()
    return [r for rows_of in per_policy for r in rows_of]


# ---------------------------------------------------------------------------------
# The results folder: atomic files, a lock, and chunks that can be verified.
# ---------------------------------------------------------------------------------

_FORMAT = 2
_META_KEY = b"scara_fault.chunk"


class StudyIntegrityError(ValueError):
    """A study folder that is incomplete or inconsistent; ``problems`` lists why."""

    def __init__(self, out: Path, problems: list[str]) -> None:
        self.problems = problems
        shown = "; ".join(problems[:5]) + (f"; and {len(problems) - 5} more" if len(problems) > 5 else "")
        super().__init__(f"{out}: {shown}")


class StudyLockedError(RuntimeError):
    """Another run holds the results folder."""


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a reader sees the old file or the whole new one."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}-", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _chunk_range(spec: StudySpec, chunk: int) -> tuple[int, int]:
    first = chunk * spec.study["chunk_size"]
    return first, min(first + spec.study["chunk_size"], spec.study["episodes"])


def _chunk_name(chunk: int) -> str:
    return f"chunk-{chunk:06d}.parquet"


def _write_chunk(out: Path, spec: StudySpec, chunk: int, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Commit one chunk (Parquet with page checksums and its identity in the metadata);
    returns its manifest entry."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    first, stop = _chunk_range(spec, chunk)
    ident = {"digest": spec.digest, "chunk": chunk, "first": first, "stop": stop, "rows": len(rows)}
    table = pa.Table.from_pylist(rows)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), _META_KEY: json.dumps(ident).encode()})
    chunks = out / "chunks"
    fd, tmp = tempfile.mkstemp(prefix=f".chunk-{chunk:06d}-", suffix=".tmp", dir=chunks)
    os.close(fd)
    try:
        pq.write_table(table, tmp, write_page_checksum=True)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        entry = {**ident, "sha256": _sha256(Path(tmp)), "bytes": os.path.getsize(tmp)}
        os.replace(tmp, chunks / _chunk_name(chunk))
        _fsync_dir(chunks)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return entry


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


def _check_chunk(spec: StudySpec, path: Path, chunk: int, entry: dict[str, Any] | None) -> tuple[str | None, str]:
    """``(None, sha256)`` when ``path`` is exactly chunk ``chunk`` of ``spec``, else
    ``(why, digest_seen)``. With a manifest entry the checksum decides; the content is
    checked in every case (identity, row count, the episode range, the policies)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    name = path.name
    if not path.is_file():
        return f"{name} is missing", ""
    size = path.stat().st_size
    if size == 0:
        return f"{name} is empty", ""
    digest = _sha256(path)
    if entry is not None and (entry.get("sha256") != digest or entry.get("bytes") != size):
        return f"{name} does not match its checksum in manifest.json (changed or damaged)", ""
    try:
        meta = pq.read_schema(path).metadata or {}
        ident = json.loads(meta[_META_KEY]) if _META_KEY in meta else None
    except (OSError, pa.ArrowException, ValueError) as exc:
        return f"{name} is not a readable Parquet file ({exc})", ""
    if not isinstance(ident, dict):
        return f"{name} carries no chunk identity (written by an older version or another program)", ""
    seen = str(ident.get("digest", ""))
    if seen != spec.digest:
        return f"{name} belongs to another study (digest {seen})", seen
    first, stop = _chunk_range(spec, chunk)
    npol = len(spec.study["policies"])
    want = {"chunk": chunk, "first": first, "stop": stop, "rows": (stop - first) * npol}
    got = {k: ident.get(k) for k in want}
    if got != want:
        return f"{name} holds {got}, expected {want} (a copied or swapped chunk)", seen
    try:
        table = pq.read_table(path, columns=["episode"], page_checksum_verification=True)
    except (OSError, pa.ArrowException, ValueError) as exc:
        return f"{name} is damaged ({exc})", seen
    episodes = np.asarray(table.column("episode").to_numpy())
    counts = (
        np.bincount(episodes - first, minlength=stop - first) if episodes.size and episodes.min() >= first else None
    )
    if table.num_rows != want["rows"] or counts is None or counts.size != stop - first or np.any(counts != npol):
        return f"{name} does not hold episodes {first}..{stop - 1} once per policy", seen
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


def verify_study(out: str | Path, spec: StudySpec | None = None) -> StudyCheck:
    """Check every chunk of a results folder against ``spec`` (default: the spec
    recorded in ``study.json``) without changing anything."""
    out = Path(out)
    manifest, _ = _read_json(out / "manifest.json")
    if spec is None:
        meta, why = _read_json(out / "study.json")
        if meta is None or not isinstance(meta.get("spec"), str):
            raise StudyIntegrityError(out, [why or "study.json has no spec"])
        spec = parse_spec(meta["spec"], check_policies=False)
    entries = manifest.get("chunks", {}) if manifest and manifest.get("digest") == spec.digest else {}
    entries = entries if isinstance(entries, dict) else {}
    check = StudyCheck({}, [], [], [], set())
    expected = {_chunk_name(c) for c in range(spec.chunks)}
    for c in range(spec.chunks):
        path = out / "chunks" / _chunk_name(c)
        entry = entries.get(str(c))
        why, seen = _check_chunk(spec, path, c, entry if isinstance(entry, dict) else None)
        if why is None:
            check.good[c] = entry if isinstance(entry, dict) else _entry_from_file(spec, c, path, seen)
            continue
        check.problems.append(why)
        if path.exists():
            check.bad.append(path)
            if seen and seen != spec.digest:
                check.foreign.add(seen)
        else:
            check.missing.append(c)
    for path in sorted((out / "chunks").glob("chunk-*.parquet")) if (out / "chunks").is_dir() else []:
        if path.name not in expected:
            check.problems.append(f"{path.name} is not a chunk of this study (it has {spec.chunks})")
            check.bad.append(path)
    return check


def _entry_from_file(spec: StudySpec, chunk: int, path: Path, sha: str) -> dict[str, Any]:
    first, stop = _chunk_range(spec, chunk)
    rows = (stop - first) * len(spec.study["policies"])
    return {
        "digest": spec.digest,
        "chunk": chunk,
        "first": first,
        "stop": stop,
        "rows": rows,
        "sha256": sha,
        "bytes": path.stat().st_size,
    }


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


def _prepare(spec: StudySpec, out: Path) -> tuple[list[int], dict[int, dict[str, Any]], list[str]]:
    """Under the lock: adopt or create the folder, verify what is there, set aside what
    is wrong. Returns the chunks to compute, the verified manifest and what was repaired."""
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    notes: list[str] = []
    meta, why = _read_json(out / "study.json")
    if meta is not None and meta.get("digest") != spec.digest:
        raise ValueError(
            f"{out} holds a different study (digest {meta.get('digest')}, this spec {spec.digest}); use another --out"
        )
    for stale in (out / "chunks").glob(".chunk-*.tmp"):  # ours: the lock is held
        stale.unlink()
    check = verify_study(out, spec)
    if meta is None:
        if check.foreign:
            raise ValueError(
                f"{out}: {why}, and its chunks belong to another study (digest {', '.join(sorted(check.foreign))}, "
                f"this spec {spec.digest}); use another --out"
            )
        if check.good or check.bad:
            notes.append(f"{why}; rewritten from this spec (its chunks carry the same digest)")
    if meta is None or meta.get("format") != _FORMAT:
        study_meta = {
            "format": _FORMAT,
            "digest": spec.digest,
            "chunks": spec.chunks,
            "episodes": spec.study["episodes"],
            "spec": spec.text,
        }
        _atomic_write(out / "study.json", (json.dumps(study_meta, indent=2) + "\n").encode())
    if check.bad:
        if (out / "DONE").exists():
            (out / "DONE").unlink()
        notes.extend(f"{p}; set aside and recomputed" for p in check.problems if not p.endswith("is missing"))
        notes.extend(f"moved {m}" for m in _quarantine(out, check.bad))
    missing = [c for c in range(spec.chunks) if c not in check.good]
    if (out / "DONE").exists() and missing:
        (out / "DONE").unlink()
        notes.append(f"DONE was present but {len(missing)} chunk(s) are missing; recomputing them")
    _write_manifest(out, spec, check.good)
    return missing, dict(check.good), notes


def _write_manifest(out: Path, spec: StudySpec, entries: dict[int, dict[str, Any]]) -> None:
    body = {"format": _FORMAT, "digest": spec.digest, "chunks": {str(c): entries[c] for c in sorted(entries)}}
    _atomic_write(out / "manifest.json", (json.dumps(body, indent=1) + "\n").encode())


def run_study(
    spec: StudySpec | str | Path,
    out: str | Path,
    *,
    backend: str = "local",
    address: str | None = None,
    progress: bool = True,
    num_threads: int | None = None,
) -> dict[str, Any]:
    """Run (or resume) a study into ``out``; returns a small status dict.

    Every start verifies the folder first (each chunk's checksum, identity, rows and
    episode range): missing chunks are computed, damaged, copied or foreign ones are
    moved to ``OUT/quarantine/`` and recomputed, and ``status["repaired"]`` says what
    was found. The folder is locked for the run: a second run on it raises
    :class:`StudyLockedError` and touches nothing.
    """
    if not isinstance(spec, StudySpec):
        spec = load_spec(spec)
    if backend not in ("local", "ray"):
        raise ValueError(f"backend = {backend!r}: expected 'local' or 'ray'")
    out = _check_out(out)
    if backend == "ray":
        _ray_module()
    out.mkdir(parents=True, exist_ok=True)
    folder = _Folder(out)
    try:
        return _run_locked(spec, out, backend, address, progress, num_threads)
    finally:
        folder.release()


def _run_locked(
    spec: StudySpec, out: Path, backend: str, address: str | None, progress: bool, num_threads: int | None
) -> dict[str, Any]:
    todo, entries, notes = _prepare(spec, out)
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

    def commit(c: int, rows: list[dict[str, Any]]) -> None:
        entries[c] = _write_chunk(out, spec, c, rows)
        _write_manifest(out, spec, entries)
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
