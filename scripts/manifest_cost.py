"""What committing one chunk costs the manifest, by the number of chunks already
committed: the journal append a study does now (one fsynced line) against rewriting the
whole manifest.json (what it did before), at 10, 1,000 and 100,000 entries; plus the
one compaction at the end of a run. Each figure is the median of --repeats runs.

    .venv/bin/python scripts/manifest_cost.py [--repeats 20]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

from scara_fault.study import parse_spec
from scara_fault.study.storage import _append_journal, _write_manifest


def entry(c: int, digest: str) -> dict:
    first = c * 2000
    return {"digest": digest, "chunk": c, "first": first, "stop": first + 2000, "rows": 4000, "sha256": "ab" * 32,
            "bytes": 812345}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    spec = parse_spec("[study]\nepisodes = 200000000\nchunk_size = 2000\n")
    print("| chunks committed | journal append (ms) | full rewrite (ms) | compaction at the end (ms) |")
    print("|---|---|---|---|")
    for n in (10, 1_000, 100_000):
        entries = {c: entry(c, spec.digest) for c in range(n)}
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp)
            # A journal of n lines, as a run that committed n chunks leaves it.
            with (out / "manifest.journal").open("w") as fh:
                for e in entries.values():
                    fh.write(json.dumps(e, separators=(",", ":")) + "\n")
            os.sync()  # the journal written above is on disk before anything is timed
            append, rewrite = [], []
            for k in range(args.repeats):
                e = entry(n + k, spec.digest)
                entries[n + k] = e
                t = time.perf_counter()
                _append_journal(out, e)
                append.append(time.perf_counter() - t)
            for _ in range(args.repeats):
                t = time.perf_counter()
                _write_manifest(out, spec, entries)
                rewrite.append(time.perf_counter() - t)
            t = time.perf_counter()
            _write_manifest(out, spec, entries)
            compact = time.perf_counter() - t
        med = statistics.median
        print(f"| {n:,} | {1e3 * med(append):.2f} | {1e3 * med(rewrite):.1f} | {1e3 * compact:.0f} |")


if __name__ == "__main__":
    main()
