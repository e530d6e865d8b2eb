"""Re-score the committed final RL models with the installed kernel and compare.

``results/rl-v3/results.json.gz`` holds every seed's per-episode test scores, computed
by the kernel that trained the models (``train/*.json`` records its build). After a
kernel change that moves trajectories (the isolation bank's decisions feed the
observation and the accommodation), this runs each final model on the same test
episodes again and prints how many episode scores moved and by how much the seed's
mean score moved. Only the final models are in the repository (the validation-selected
checkpoints are not), so the val-best rows cannot be re-scored this way.

    python scripts/rescore_rl.py
"""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np

from scara_fault.benchmark import evaluate
from scara_fault.suites import get_suite

ROOT = Path(__file__).resolve().parents[1] / "results" / "rl-v3"
RECIPE = "ppo-score-standard-v3-h8-10000k-fast"
SEEDS = (0, 1000, 2000, 3000, 4000)


def main() -> None:
    results = json.loads(gzip.open(ROOT / "results.json.gz").read())
    print("| suite | seed | episodes whose score moved | mean score, committed | mean score, now |")
    print("|---|---|---|---|---|")
    for sid in ("standard-v3", "hard-v3"):
        committed = results["suites"][sid][RECIPE]["scores"]
        suite = get_suite(sid)
        for old, seed in zip(committed, SEEDS, strict=True):
            ms = evaluate(str(ROOT / "models" / f"{RECIPE}-s{seed}.npz"), suite, role="supervisor")
            new, old = np.array([m.score for m in ms]), np.array(old)
            moved = int(np.sum(np.abs(new - old) > 1e-9))
            print(f"| {sid} | {seed} | {moved} of {len(new)} | {old.mean():.3f} | {new.mean():.3f} |", flush=True)


if __name__ == "__main__":
    main()
