"""Train RL supervisors with several seeds and set them against the analytic FTC.

    python examples/rl_supervisor.py train --seed 0 --seed 1000 --seed 2000
    python examples/rl_supervisor.py evaluate

``train`` runs the recipe (PPO, ``reward="score"`` with healthy and faulty episodes
50/50, ``history`` stacked observations, a suite's env configuration, ``standard-v2``
by default) once per seed into ``runs/rl/<recipe>-s<seed>/`` (checkpoints every 100k steps with their
normalisation). ``evaluate`` scores every run's final model on ``standard-v2`` and
``hard-v2`` and every checkpoint on half of ``standard-v2`` (the learning curve), and
writes ``runs/rl/results.json``, ``runs/rl/results.md`` and ``runs/rl/curve.png``.

Aggregates follow rliable's recommendations: the interquartile mean (IQM) of the
per-episode scores pooled over seeds, with a stratified bootstrap CI (resampling
episodes within each seed, 2000 resamples), next to the analytic FTC's and NoFTC's
(one run each: they are deterministic).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path("runs/rl")
SUITES = ("standard-v2", "hard-v2")


def recipe_name(suite: str, history: int, steps: int, lr: str = "constant") -> str:
    return f"ppo-score-{suite}-h{history}-{steps // 1000}k" + ("-lin" if lr == "linear" else "")


def cmd_train(args: argparse.Namespace) -> None:
    from scara_fault.train import train

    for seed in args.seed:
        out = ROOT / f"{recipe_name(args.suite, args.history, args.timesteps, args.lr_schedule)}-s{seed}"
        train(
            "ppo",
            timesteps=args.timesteps,
            seed=seed,
            num_envs=16,
            out=out,
            tensorboard=False,
            checkpoint_every=100_000,
            reward="score",
            suite=args.suite,
            history=args.history,
            lr_schedule=args.lr_schedule,
        )
        print(f"trained {out}", flush=True)


def _episode_scores(policy: Any, suite: Any, history: int, **kw: Any) -> np.ndarray:
    from scara_fault.benchmark import evaluate

    return np.array([m.score for m in evaluate(policy, suite, history=history, **kw)])


def _healthy_mask(suite: Any) -> np.ndarray:
    return np.array([not e.faults for e in suite.episodes])


def composite(scores: np.ndarray, healthy: np.ndarray) -> float:
    """The benchmark's composite score: healthy and faulty means, equally weighted."""
    return float(0.5 * scores[healthy].mean() + 0.5 * scores[~healthy].mean())


def iqm(x: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50 % (rliable's IQM)."""
    x = np.sort(np.asarray(x, dtype=np.float64).ravel())
    n = len(x)
    lo, hi = int(np.floor(0.25 * n)), int(np.ceil(0.75 * n))
    return float(x[lo:hi].mean())


def stratified_bootstrap(
    runs: list[np.ndarray], healthy: np.ndarray, stat: str, resamples: int = 2000, seed: int = 0
) -> tuple[float, float, float]:
    """``stat`` ("composite" averaged over runs, or "iqm" over the pooled per-episode
    scores balanced healthy/faulty) with a 95 % CI from resampling episodes within each
    run and each class (the strata)."""
    rng = np.random.default_rng(seed)

    def value(rs: list[np.ndarray], hs: list[np.ndarray]) -> float:
        if stat == "composite":
            return float(np.mean([composite(r, h) for r, h in zip(rs, hs, strict=True)]))
        # IQM of the composite's two populations, each weighted 1/2 (as the score weights them).
        return 0.5 * iqm(np.concatenate([r[h] for r, h in zip(rs, hs, strict=True)])) + 0.5 * iqm(
            np.concatenate([r[~h] for r, h in zip(rs, hs, strict=True)])
        )

    point = value(runs, [healthy] * len(runs))
    idx_h, idx_f = np.flatnonzero(healthy), np.flatnonzero(~healthy)
    boots = []
    for _ in range(resamples):
        rs, hs = [], []
        for r in runs:
            pick = np.concatenate([rng.choice(idx_h, len(idx_h)), rng.choice(idx_f, len(idx_f))])
            rs.append(r[pick])
            hs.append(healthy[pick])
        boots.append(value(rs, hs))
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return point, float(lo), float(hi)


def _as_policy_dir(zip_path: Path, pkl_path: Path, tmp: Path) -> Path:
    """A checkpoint as the ``model.zip`` + ``vecnormalize.pkl`` pair load_policy reads."""
    d = tmp / zip_path.stem
    d.mkdir(parents=True, exist_ok=True)
    shutil.copy(zip_path, d / "model.zip")
    shutil.copy(pkl_path, d / "vecnormalize.pkl")
    return d / "model.zip"


def cmd_evaluate(args: argparse.Namespace) -> None:
    import dataclasses

    from scara_fault.suites import get_suite

    runs = sorted(p for p in ROOT.glob("ppo-*-s*") if (p / "model.zip").exists())
    if not runs:
        raise SystemExit("no trained runs under runs/rl: run `train` first")
    recipes: dict[str, list[Path]] = {}
    for r in runs:
        recipes.setdefault(r.name.rsplit("-s", 1)[0], []).append(r)
    results: dict[str, Any] = {"suites": {}, "curves": {}}
    if args.only:  # re-evaluate these recipes, keep the rest of results.json
        results = json.loads((ROOT / "results.json").read_text())
        recipes = {k: v for k, v in recipes.items() if k in args.only}
    for sid in SUITES:
        suite = get_suite(sid)
        healthy = _healthy_mask(suite)
        row: dict[str, Any] = results["suites"].get(sid, {})
        for base in ("analytic-adaptive", "noftc") if not args.only else ():
            s = _episode_scores(base, suite, 1)
            row[base] = {
                "composite": stratified_bootstrap([s], healthy, "composite"),
                "iqm": stratified_bootstrap([s], healthy, "iqm"),
                "runs": 1,
            }
        for name, paths in recipes.items():
            meta = json.loads((paths[0] / "train.json").read_text())
            scores = [_episode_scores(str(p / "model.zip"), suite, meta["history"], vecnormalize="load") for p in paths]
            row[name] = {
                "composite": stratified_bootstrap(scores, healthy, "composite"),
                "iqm": stratified_bootstrap(scores, healthy, "iqm"),
                "per_seed": [composite(s, healthy) for s in scores],
                "runs": len(paths),
                "timesteps": meta["timesteps"],
            }
        results["suites"][sid] = row
    # Learning curves: every checkpoint on half (the even episodes) of the suite whose
    # env configuration the recipe trained in, next to the analytic FTC on the same half.
    with tempfile.TemporaryDirectory() as tmp:
        for name, paths in recipes.items():
            meta = json.loads((paths[0] / "train.json").read_text())
            full = get_suite(meta["suite"])
            half = dataclasses.replace(full, episodes=full.episodes[::2])
            healthy = _healthy_mask(half)
            curve: dict[int, list[float]] = {}
            for p in paths:
                zips = sorted((p / "checkpoints").glob("ppo_*_steps.zip"), key=lambda z: int(z.stem.split("_")[-2]))
                for z in zips[1::2] if len(zips) > 10 else zips:  # at most ~15 points per run
                    steps = int(z.stem.split("_")[-2])
                    pkl = z.with_name(f"ppo_vecnormalize_{steps}_steps.pkl")
                    pol = _as_policy_dir(z, pkl, Path(tmp))
                    s = _episode_scores(str(pol), half, meta["history"], vecnormalize="load")
                    curve.setdefault(steps, []).append(composite(s, healthy))
            base = composite(_episode_scores("analytic-adaptive", half, 1), healthy)
            results["curves"][name] = {
                "suite": meta["suite"],
                "analytic": base,
                "points": {str(k): v for k, v in sorted(curve.items())},
            }
    (ROOT / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    (ROOT / "results.md").write_text(markdown(results) + "\n")
    plot(results, ROOT / "curve.png")
    print(markdown(results))


def markdown(results: dict[str, Any]) -> str:
    rows = [
        "| suite | policy | runs | composite score [95 % CI] | IQM score [95 % CI] | per seed |",
        "|---|---|---|---|---|---|",
    ]
    for sid, row in results["suites"].items():
        for name, r in row.items():
            c, q = r["composite"], r["iqm"]
            seeds = ", ".join(f"{x:.1f}" for x in r.get("per_seed", [])) or "-"
            rows.append(
                f"| {sid} | {name} | {r['runs']} | {c[0]:.1f} [{c[1]:.1f}, {c[2]:.1f}] "
                f"| {q[0]:.1f} [{q[1]:.1f}, {q[2]:.1f}] | {seeds} |"
            )
    return "\n".join(rows)


def plot(results: dict[str, Any], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        print("matplotlib missing: no curve.png")
        return
    suites = sorted({c["suite"] for c in results["curves"].values()})
    fig, axes = plt.subplots(1, len(suites), figsize=(6 * len(suites), 3.6), squeeze=False)
    for ax, sid in zip(axes[0], suites, strict=True):
        curves = {name: c for name, c in results["curves"].items() if c["suite"] == sid}
        for name, c in curves.items():
            steps = np.array([int(k) for k in c["points"]])
            vals = [np.array(v) for v in c["points"].values()]
            ax.plot(steps, [v.mean() for v in vals], label=f"{name} (mean of {len(vals[-1])} seeds)")
            ax.fill_between(steps, [v.min() for v in vals], [v.max() for v in vals], alpha=0.25)
        # The same suite half for every recipe of this panel: one analytic line.
        ax.axhline(next(iter(curves.values()))["analytic"], color="k", ls="--", label="analytic FTC")
        ax.set_title(f"half of {sid} (band: min-max over seeds)", fontsize=9)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("composite score")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("--seed", type=int, action="append", required=True)
    t.add_argument("--timesteps", type=int, default=1_000_000)
    t.add_argument("--history", type=int, default=8)
    t.add_argument("--suite", default="standard-v2", help="the env configuration to train in")
    t.add_argument("--lr-schedule", default="constant", choices=("constant", "linear"))
    t.set_defaults(func=cmd_train)
    e = sub.add_parser("evaluate")
    e.add_argument("--only", action="append", help="re-evaluate only this recipe (repeatable)")
    e.set_defaults(func=cmd_evaluate)
    args = p.parse_args()
    args.func(args)


if __name__ == "__main__":
    main()
