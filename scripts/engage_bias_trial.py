"""Does a supervising PPO run collapse to "always engage" from a given initial engage logit?

    python scripts/engage_bias_trial.py --role isolator --bias 0 --bias -5 [--recipe default] [--steps 200000]

Trains ``--steps`` with each ``--bias`` (seed 0, score reward, standard-v2's env), then
prints the trained policy's false-alarm rate on the healthy episodes of standard-v2's
validation split, its detection rate and score (JSON lines). About 2 minutes per bias
with the default recipe, 20 s with the fast one. Needs the train extra.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--role", default="isolator", choices=("supervisor", "isolator"))
    p.add_argument("--bias", type=float, action="append", required=True)
    p.add_argument("--recipe", default="default", choices=("default", "fast"))
    p.add_argument("--steps", type=int, default=200_000)
    args = p.parse_args()
    from scara_fault.benchmark import evaluate, summarize
    from scara_fault.suites import get_suite
    from scara_fault.train import train

    val = get_suite("standard-v2", "validation")
    for bias in args.bias:
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            out = train(
                "ppo",
                role=args.role,
                timesteps=args.steps,
                recipe=args.recipe,
                reward="score",
                suite="standard-v2",
                out=Path(tmp) / "run",
                tensorboard=False,
                checkpoint_every=10**9,
                initial_action_bias=bias,
            )
            seconds = time.perf_counter() - t
            m = summarize(evaluate(str(out / "policy.npz"), val, role=args.role)).metrics
        row = {"role": args.role, "recipe": args.recipe, "bias": bias, "steps": args.steps, "seconds": round(seconds)}
        row |= {k: round(m[k][0], 3) for k in ("false_alarm_rate", "detection_rate", "score")}
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
