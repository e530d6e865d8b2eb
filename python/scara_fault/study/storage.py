"""A study's folder: chunked Parquet results with their manifest and journal, integrity
checks, locking, quarantine of damaged files, and reading the results back."""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scara_fault.study.spec import StudySpec, _changed_inputs, _file_sha256, _inputs_digest, parse_spec

if sys.version_info >= (3, 11):
    pass
else:  # pragma: no cover
    pass  # type: ignore[import-not-found, unused-ignore]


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
