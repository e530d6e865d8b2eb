"""Running a study: one chunk's episodes through the batched kernel, the preflight of a
run, and the local and Ray drivers that fill the folder chunk by chunk."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from scara_fault.study.spec import (
    SpecError,
    StudySpec,
    _view_groups,
    code_in_spec,
    load_spec,
    sample_episode,
    study_inputs,
)
from scara_fault.study.storage import (
    StudyIntegrityError,
    _atomic_write,
    _check_out,
    _chunk_range,
    _Folder,
    _prepare,
    _write_chunk,
    _write_manifest,
    _write_meta,
    verify_study,
)

if sys.version_info >= (3, 11):
    pass
else:  # pragma: no cover
    pass  # type: ignore[import-not-found, unused-ignore]


def run_chunk(spec: StudySpec, chunk: int, num_threads: int | None = None) -> list[dict[str, Any]]:
    """All rows of chunk ``chunk`` (deterministic: the same wherever it runs). Each
    policy runs in an env with the observation history and kind its file records (as
    the benchmark does), the policies of one such view together."""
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
    for (history, observation), members in sorted(_view_groups(s["policies"]).items()):
        env = ScaraFaultVectorEnv(
            num_envs=n,
            role=s["role"],
            preset=s["preset"],
            max_episode_steps=s["max_episode_steps"],
            autoreset_mode="disabled",
            ground_truth=True,
            num_threads=num_threads,
            history=history,
            observation=observation,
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
    for (history, observation), members in sorted(_view_groups(s["policies"]).items()):
        env = ScaraFaultVectorEnv(
            num_envs=1,
            role=s["role"],
            preset=s["preset"],
            autoreset_mode="disabled",
            history=history,
            observation=observation,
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
