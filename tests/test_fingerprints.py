"""What no refactor may change, pinned: every benchmark suite's episodes (v1 and v2),
the first 300 episodes of each packaged study spec, and 500-step rollouts of the single
and the vector env per role (scripts/fingerprint.py computes them). A change that is
meant to move one of them regenerates tests/fingerprints.json with
``python scripts/fingerprint.py > tests/fingerprints.json`` in the same commit, and says
why."""

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _fingerprints():
    spec = importlib.util.spec_from_file_location("fingerprint", ROOT / "scripts" / "fingerprint.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.fingerprints()


def test_suites_studies_and_rollouts_match_their_pinned_fingerprints():
    pinned = json.loads((ROOT / "tests" / "fingerprints.json").read_text())
    now = _fingerprints()
    assert sorted(now) == sorted(pinned), "the fingerprinted items changed"
    moved = {k: (pinned[k], now[k]) for k in pinned if pinned[k] != now[k]}
    assert not moved, f"changed (pinned, now): {moved}"
