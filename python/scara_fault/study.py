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
    joint = {choice = [0, 1, 2]}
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

from scara_fault._core import FAULT_KINDS, FAULT_MAGNITUDES, FAULT_PROFILES

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["StudySpec", "load_spec", "parse_spec", "run_study", "read_results", "SpecError"]


class SpecError(ValueError):
    """A malformed study spec; the message starts with the TOML key path."""


_SIGNED = {"actuator_bias", "sensor_bias", "sensor_drift", "misbalance"}

# section -> key -> (kind of value, check) ; kinds: "float", "int", "str", "bool"
_SCHEMA: dict[str, dict[str, tuple[str, Any]]] = {
    "study": {
        "name": ("str", None),
        "episodes": ("int", (1, None)),
        "seed": ("int", (0, 2**32 - 1)),
        "chunk_size": ("int", (1, 1_000_000)),
        "policies": ("list[str]", None),
        "role": ("str", ("supervisor", "isolator")),
        "max_episode_steps": ("int", (1, 100_000)),
        "preset": ("str", ("randomized", "paper")),
        "num_envs": ("int", (1, 100_000)),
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
        if len(arg) != 2:
            raise SpecError(f"{p}: expected [low, high], got {len(arg)} values")
        for i, x in enumerate(arg):
            _check_scalar(f"{p}[{i}]", "float", check, x)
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


def parse_spec(text: str) -> StudySpec:
    """Parse and validate a TOML spec; raises :class:`SpecError` naming the key path."""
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
    from scara_fault.benchmark import load_policy

    for i, p in enumerate(study["policies"]):
        try:
            if p.endswith((".zip", ".npz")) and not Path(p).is_file():
                raise FileNotFoundError(f"policy file {p!r} does not exist")
            if not p.endswith((".zip", ".npz")):
                load_policy(p, study["role"], None)
        except (ValueError, FileNotFoundError, TypeError) as exc:
            raise SpecError(f"study.policies[{i}]: {exc}") from None
    return StudySpec(study, params, text)


def load_spec(path: str | Path) -> StudySpec:
    """Read and validate a spec file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"study spec {str(path)!r} does not exist")
    return parse_spec(path.read_text())


def _draw(rng: np.random.Generator, v: Any) -> Any:
    if not isinstance(v, dict):
        return v
    ((dist, arg),) = v.items()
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
    kind, joint = str(_draw(rng, f["kind"])), int(_draw(rng, f["joint"]))
    scale, onset, profile = (
        float(_draw(rng, f["magnitude_scale"])),
        float(_draw(rng, f["onset"])),
        str(_draw(rng, f["profile"])),
    )
    lo, hi = FAULT_MAGNITUDES[kind]
    magnitude = 0.5 * (lo + hi) * scale
    if kind in ("actuator_lock", "sensor_stuck"):
        magnitude = 1.0
    if kind == "actuator_gain":
        magnitude = min(magnitude, 0.95)
    if kind == "actuator_saturation":
        magnitude = min(magnitude, 1.0)
    if kind in _SIGNED and rng.random() < 0.5:
        magnitude = -magnitude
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
    from scara_fault.benchmark import load_policy, rollout_batch
    from scara_fault.vector import ScaraFaultVectorEnv

    s = spec.study
    first = chunk * s["chunk_size"]
    eps = [sample_episode(spec, i) for i in range(first, min(first + s["chunk_size"], s["episodes"]))]
    n = max(1, min(s["num_envs"], len(eps)))
    env = ScaraFaultVectorEnv(
        num_envs=n,
        role=s["role"],
        preset=s["preset"],
        max_episode_steps=s["max_episode_steps"],
        autoreset_mode="disabled",
        ground_truth=True,
        num_threads=num_threads,
    )
    rows: list[dict[str, Any]] = []
    try:
        for pspec in s["policies"]:
            pname, pol = load_policy(pspec, s["role"], env)
            for start in range(0, len(eps), n):
                batch = eps[start : start + n]
                results = rollout_batch(
                    env,
                    pol,
                    pname,
                    [e["row"]["episode_seed"] for e in batch],
                    [e["faults"] for e in batch],
                    s["max_episode_steps"],
                    configs=[e["env"] for e in batch],
                )
                for e, r in zip(batch, results, strict=True):
                    r.pop("healthy")
                    rows.append({**e["row"], "policy": pname, **r})
    finally:
        env.close()
    return rows


def _write_chunk(out: Path, chunk: int, rows: list[dict[str, Any]]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pylist(rows)
    chunks = out / "chunks"
    fd, tmp = tempfile.mkstemp(prefix=f".chunk-{chunk:06d}-", suffix=".tmp", dir=chunks)
    os.close(fd)
    try:
        pq.write_table(table, tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, chunks / f"chunk-{chunk:06d}.parquet")
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _prepare(spec: StudySpec, out: Path) -> list[int]:
    out.mkdir(parents=True, exist_ok=True)
    (out / "chunks").mkdir(exist_ok=True)
    manifest = out / "study.json"
    meta = {"digest": spec.digest, "chunks": spec.chunks, "episodes": spec.study["episodes"], "spec": spec.text}
    if manifest.exists():
        old = json.loads(manifest.read_text())
        if old.get("digest") != spec.digest:
            raise ValueError(
                f"{out} holds a different study (digest {old.get('digest')}, this spec {spec.digest}); "
                "use another --out"
            )
    else:
        manifest.write_text(json.dumps(meta, indent=2) + "\n")
    for stale in (out / "chunks").glob(".chunk-*.tmp"):
        stale.unlink()
    return [c for c in range(spec.chunks) if not (out / "chunks" / f"chunk-{c:06d}.parquet").exists()]


def run_study(
    spec: StudySpec | str | Path,
    out: str | Path,
    *,
    backend: str = "local",
    address: str | None = None,
    progress: bool = True,
    num_threads: int | None = None,
) -> dict[str, Any]:
    """Run (or resume) a study into ``out``; returns a small status dict."""
    if not isinstance(spec, StudySpec):
        spec = load_spec(spec)
    if backend not in ("local", "ray"):
        raise ValueError(f"backend = {backend!r}: expected 'local' or 'ray'")
    out = Path(out)
    if (out / "DONE").exists():
        _prepare(spec, out)
        return {"status": "already complete", "chunks": spec.chunks, "computed": 0, "seconds": 0.0}
    todo = _prepare(spec, out)
    bar = None
    if progress:
        from tqdm import tqdm

        done = spec.chunks - len(todo)
        bar = tqdm(
            total=spec.study["episodes"],
            initial=min(done * spec.study["chunk_size"], spec.study["episodes"]),
            unit="episode",
            desc=spec.study["name"],
        )
    t0 = time.perf_counter()
    size = spec.study["chunk_size"]

    def advance(c: int) -> None:
        if bar is not None:
            bar.update(min(size, spec.study["episodes"] - c * size))

    try:
        if backend == "local":
            for c in todo:
                _write_chunk(out, c, run_chunk(spec, c, num_threads))
                advance(c)
        else:
            _run_ray(spec, out, todo, address, advance)
    finally:
        if bar is not None:
            bar.close()
    (out / "DONE").write_text(json.dumps({"digest": spec.digest, "chunks": spec.chunks}) + "\n")
    seconds = time.perf_counter() - t0
    return {"status": "complete", "chunks": spec.chunks, "computed": len(todo), "seconds": seconds}


def _run_ray(spec: StudySpec, out: Path, todo: list[int], address: str | None, advance: Any) -> None:
    try:
        import ray
    except ImportError as exc:
        raise ImportError("the ray backend needs Ray: pip install 'scara-fault[ray]'") from exc
    started = not ray.is_initialized()
    if started:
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
                _write_chunk(out, c, ray.get(ref))
                advance(c)
    finally:
        if started:
            ray.shutdown()


def read_results(out: str | Path) -> Any:
    """All rows of a study folder as a pyarrow Table, sorted by (episode, policy)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = sorted((Path(out) / "chunks").glob("chunk-*.parquet"))
    if not files:
        raise FileNotFoundError(f"{out} has no results (no chunks/chunk-*.parquet)")
    table = pa.concat_tables([pq.read_table(f) for f in files])
    return table.sort_by([("episode", "ascending"), ("policy", "ascending")])
