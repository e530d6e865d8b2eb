"""Training throughput of ``scara-fault train``: environment steps per second of PPO
training (rollouts and updates, wall time of ``model.learn``) for each recipe, measured
side by side in one process and alternated, next to the anchor of the same run: the
native vector env stepped alone with random actions (what the kernel allows).

    python benchmarks/train_speed.py [--steps 65536] [--repeats 2] [--busy] [--out out]

``--busy`` runs one competing CPU-bound process throughout (a user's machine is never
idle). Rows: the default recipe (16 sub-envs) with one torch thread (the default) and
with torch's own thread count (what ``train`` did before it set one), the fast recipe
(256 sub-envs, minibatches of 4096) with one torch thread. Writes ``train_speed.md``.
Needs the train extra.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def _spin() -> None:  # pragma: no cover - the competing process
    x = 0
    while True:
        x += 1


def env_alone(num_envs: int, steps: int) -> float:
    """Env steps/s of the native vector env with random supervisor actions (the anchor)."""
    from scara_fault.vector import ScaraFaultVectorEnv

    env = ScaraFaultVectorEnv(num_envs=num_envs, role="supervisor", preset="randomized", reward_mode="score")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = (rng.random((256, num_envs)) < 0.01).astype(np.int64)
    t = time.perf_counter()
    for i in range(steps // num_envs):
        env.step(acts[i % 256])
    dt = time.perf_counter() - t
    env.close()
    return (steps // num_envs) * num_envs / dt


def train_rate(recipe: str, torch_threads: int | None, steps: int) -> float:
    """Env steps/s of ``train`` (the supervisor on the score reward, standard-v3's env)."""
    import json

    from scara_fault.train import train

    with tempfile.TemporaryDirectory() as tmp:
        out = train(
            "ppo",
            role="supervisor",
            timesteps=steps,
            reward="score",
            suite="standard",
            out=Path(tmp) / "run",
            tensorboard=False,
            checkpoint_every=10**9,
            recipe=recipe,
            torch_threads=torch_threads,
        )
        return steps / json.loads((out / "train.json").read_text())["train_seconds"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=65536, help="env steps per measurement")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--busy", action="store_true", help="one competing CPU-bound process throughout")
    p.add_argument("--out", default="out")
    args = p.parse_args()
    import torch

    default_threads = torch.get_num_threads()
    rows = {
        "env alone, 16 sub-envs (anchor)": lambda: env_alone(16, args.steps),
        "env alone, 256 sub-envs (anchor)": lambda: env_alone(256, args.steps),
        "train, default recipe, 1 torch thread": lambda: train_rate("default", 1, args.steps),
        f"train, default recipe, torch's {default_threads} threads": lambda: train_rate(
            "default", default_threads, args.steps // 4
        ),
        "train, fast recipe, 1 torch thread": lambda: train_rate("fast", 1, 4 * args.steps),
    }
    spin = None
    if args.busy:
        spin = mp.get_context("spawn").Process(target=_spin, daemon=True)
        spin.start()
    try:
        got: dict[str, list[float]] = {k: [] for k in rows}
        for _ in range(args.repeats):  # alternated: every row once per round
            for name, fn in rows.items():
                got[name].append(fn())
                print(f"{name}: {got[name][-1]:,.0f} env steps/s", flush=True)
    finally:
        if spin is not None:
            spin.terminate()
    med = {k: statistics.median(v) for k, v in got.items()}
    anchor16, anchor256 = med["env alone, 16 sub-envs (anchor)"], med["env alone, 256 sub-envs (anchor)"]
    load = "one competing CPU-bound process" if args.busy else "no competing process"
    lines = [
        f"PPO training throughput ({os.cpu_count()} CPUs, {load}; median of {args.repeats} alternated rounds; "
        f"`python benchmarks/train_speed.py{' --busy' if args.busy else ''}`)",
        "",
        "| what | env steps/s | vs env alone, same sub-envs |",
        "|---|---|---|",
    ]
    for name, v in med.items():
        anchor = anchor256 if "256" in name or "fast" in name else anchor16
        lines.append(f"| {name} | {v:,.0f} | {v / anchor:.3f}x |")
    text = "\n".join(lines) + "\n"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / ("train_speed_busy.md" if args.busy else "train_speed.md")).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
