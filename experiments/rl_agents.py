"""Train RL agents of every role with several seeds and set them against the analytic FTC.

    python experiments/rl_agents.py train --seed 0 --seed 1000 --seed 2000                 # PPO supervisor
    python experiments/rl_agents.py train --role isolator --seed 0 --seed 1000 --seed 2000
    python experiments/rl_agents.py train --role controller --algo sac --seed 0 --seed 1000 --seed 2000
    python experiments/rl_agents.py train --algo recurrent-ppo --history 1 --seed 0 ...   # LSTM memory
    python experiments/rl_agents.py train --prior analytic --seed 0 ...   # a residual on the analytic FTC
    python experiments/rl_agents.py train --role controller --prior analytic --recipe fast --seed 0 ...   # on eq. 17
    python experiments/rl_agents.py evaluate
    python experiments/rl_agents.py rescore    # results/rl-v3's final models, this kernel

``train`` runs a recipe once per seed into ``runs/rl/<recipe>-s<seed>/`` (checkpoints
every 100k steps with their normalisation). Supervising roles (``supervisor``,
``isolator``) train on ``reward="score"`` with healthy and faulty episodes 50/50 and
``history`` stacked observations; the controller on the tracking reward (its objective);
all in a suite's env configuration (``standard-v3`` by default), never on its episodes.

``evaluate`` scores every checkpoint on half of the *validation* split of its training
suite (the learning curve; seeds disjoint from training and test), then on the test
suites ``standard-v3`` and ``hard-v3`` every run's final model and, as
``<recipe> (val-best)``, the checkpoint of each seed that scored best on validation,
next to the analytic counterpart of its role and NoFTC. Each recipe's result is kept in
``runs/rl/eval/<recipe>.json`` (``evaluate --only NAME`` recomputes one, and several
can run side by side); ``evaluate`` computes what is missing and writes
``runs/rl/results.json``, ``results.md``, ``curve.png`` and ``profiles.png``:

- supervising roles: the composite score (the mean over seeds of each seed's score) and
  rliable's IQM of the seeds' scores, the paired difference to each classical baseline
  of the role (the analytic FTC with the guaranteed and with the calibrated threshold)
  and the probability of improvement over each (rliable's: the fraction of seeds that
  beat it), every CI from a bootstrap that resamples the shared test episodes (within
  the healthy and faulty classes, the same for every policy) *and* the seeds
  (:mod:`scara_fault.stats`, 2000 resamples; three copies of one run give the one-run
  CI); the isolator's isolation accuracy (named joints correct, over detected faults);
  performance profiles of the faulty episodes' scores (rliable, ``profiles.png``).
- controller: post-fault RMSE per joint (faulty episodes, from the onset), RMSE in
  healthy episodes and the mean tracking return, each a mean over seeds with the same
  two-level bootstrap CI, and the diverged episodes.

The baselines are deterministic: one run each.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from scara_fault.layout import SUPERVISING_ROLES

ROOT = Path("runs/rl")
SUITES = ("standard-v3", "hard-v3")
SUPERVISING = SUPERVISING_ROLES  # the kernel's role table
BASELINES = ("analytic-adaptive", "analytic-calibrated", "noftc")
CONTROL_METRICS = ("rmse_q1", "rmse_q2", "rmse_q3", "healthy_rmse_q1", "healthy_rmse_q2", "healthy_rmse_q3", "return")
#: The controller metrics compared with the analytic controller episode by episode.
PAIRED_CONTROL_METRICS = ("return", "rmse_q1", "rmse_q2", "rmse_q3")


def recipe_name(
    algo: str,
    role: str,
    suite: str,
    history: int,
    steps: int,
    lr: str = "constant",
    prior: str | None = None,
    recipe: str = "default",
) -> str:
    """``ppo-score-standard-v2-h8-2000k-lin`` for the PPO supervisor (the first recipe's
    name), ``ppo-or-analytic-...`` for it on the analytic prior,
    ``<algo>-<role>-<suite>-h<history>-<k>k[-lin][-fast]`` otherwise
    (``<algo>-<role>-plus-analytic-...`` for another role on the prior)."""
    head = "ppo-score" if (algo, role) == ("ppo", "supervisor") else f"{algo}-{role}"
    if prior:
        head = f"{algo}-or-{prior}" if role == "supervisor" else f"{head}-plus-{prior}"
    tail = ("-lin" if lr == "linear" else "") + ("" if recipe == "default" else f"-{recipe}")
    return f"{head}-{suite}-h{history}-{steps // 1000}k" + tail


def cmd_train(args: argparse.Namespace) -> None:
    from scara_fault.train import train

    for seed in args.seed:
        name = recipe_name(
            args.algo, args.role, args.suite, args.history, args.timesteps, args.lr_schedule, args.prior, args.recipe
        )
        if args.initial_action_bias is not None:
            name += f"-bias{args.initial_action_bias:g}"
        if args.initial_log_std is not None:
            name += f"-logstd{args.initial_log_std:g}"
        if args.observation != "diagnostic":
            name += f"-{args.observation}"
        if args.isolator_action != "multi_binary":
            name += f"-{args.isolator_action.replace('_', '')}"
        reward = args.reward or ("score" if args.role in SUPERVISING else "tracking")
        if reward == "isolation_score":
            name += "-isoreward"
        out = ROOT / f"{name}-s{seed}"
        train(
            args.algo,
            role=args.role,
            timesteps=args.timesteps,
            seed=seed,
            num_envs=16 if args.recipe == "default" else None,  # the fast recipe's own count
            out=out,
            tensorboard=False,
            # About ten checkpoints a run (at least every 100k steps): the validation curve.
            checkpoint_every=args.checkpoint_every or max(100_000, args.timesteps // 10),
            reward=reward,
            suite=args.suite,
            history=args.history,
            lr_schedule=args.lr_schedule,
            prior=args.prior,
            initial_action_bias=args.initial_action_bias,
            initial_log_std=args.initial_log_std,
            recipe=args.recipe,
            observation=args.observation,
            isolator_action=args.isolator_action,
        )
        print(f"trained {out}", flush=True)


# --- statistics --------------------------------------------------------------------


def composite(scores: np.ndarray, healthy: np.ndarray) -> float:
    """The benchmark's composite score: healthy and faulty means, equally weighted."""
    return float(0.5 * scores[healthy].mean() + 0.5 * scores[~healthy].mean())


# The multi-seed statistics (the two-level bootstrap over the shared test episodes and
# the seeds, rliable's run-level IQM and probability of improvement) are
# scara_fault.stats: bootstrap_ci, difference_ci, improvement_probability.


# --- evaluation --------------------------------------------------------------------


def _metrics(policy: Any, suite: Any, role: str, history: int, **kw: Any) -> list[Any]:
    from scara_fault.benchmark import evaluate

    return evaluate(policy, suite, role=role, history=history, **kw)


_GUARANTEED: dict[tuple[Any, ...], list[Any]] = {}


def _guaranteed(suite: Any, role: str) -> list[Any]:
    """The guaranteed baseline's episodes on ``suite`` in ``role``, evaluated once (its
    row, its validation value and every row's class mask come from them)."""
    key = (suite.id, suite.split, len(suite.episodes), role)
    if key not in _GUARANTEED:
        _GUARANTEED[key] = _metrics("analytic-adaptive", suite, role, 1)
    return _GUARANTEED[key]


def _healthy_mask(suite: Any, role: str) -> np.ndarray:
    """The benchmark's classes of the suite's episodes (score v3: a drawn fault that never
    acts makes the episode healthy, ``EpisodeMetrics.healthy``) as the guaranteed
    baseline's episodes have them: one mask shared by every row of a suite, so that the
    baselines' composites are the benchmark's own and the differences are paired. (A
    policy's own inert set can differ in a few episodes: 2 of 1428 for one seed on
    hard-v3.)"""
    return np.array([m.healthy for m in _guaranteed(suite, role)])


def supervising_row(runs: list[list[Any]], healthy: np.ndarray, role: str) -> dict[str, Any]:
    """The composite over runs (mean, and rliable's IQM over the runs) with CIs that
    resample the shared episodes and the seeds (:mod:`scara_fault.stats`)."""
    from scara_fault.stats import bootstrap_ci

    scores = [np.array([m.score for m in r]) for r in runs]
    matrix = np.stack(scores)
    row: dict[str, Any] = {
        "composite": tuple(bootstrap_ci(matrix, healthy)),
        "iqm": tuple(bootstrap_ci(matrix, healthy, aggregate="iqm")),
        "per_seed": [composite(s, healthy) for s in scores],
        "scores": [s.tolist() for s in scores],
        "healthy": healthy.tolist(),
        "runs": len(runs),
    }
    if role == "isolator":
        acc = [np.mean([m.isolation == "correct" for m in r if m.outcome == "detected"] or [np.nan]) for r in runs]
        row["isolation_accuracy"] = [float(a) for a in acc]
    return row


def controller_row(runs: list[list[Any]], healthy: np.ndarray) -> dict[str, Any]:
    """Per metric of ``CONTROL_METRICS``: the mean over seeds of each seed's episode
    mean, with a CI that resamples the shared episodes and the seeds."""
    from scara_fault.stats import bootstrap_ci

    row: dict[str, Any] = {"runs": len(runs), "diverged": [int(sum(m.diverged for m in r)) for r in runs]}
    for key in CONTROL_METRICS:
        if key == "return":
            field, mask = "episode_return", np.ones_like(healthy)
        elif key.startswith("healthy_"):
            field, mask = key.removeprefix("healthy_"), healthy
        else:
            field, mask = key, ~healthy
        sub = [np.array([getattr(m, field) for m in r])[mask] for r in runs]
        row[key] = tuple(bootstrap_ci(np.stack(sub)))
        row[f"{key}_per_seed"] = [float(s.mean()) for s in sub]
        if key in PAIRED_CONTROL_METRICS:  # per episode, for the paired differences
            row[f"{key}_values"] = [s.tolist() for s in sub]
    return row


def recipe_row(runs: list[list[Any]], healthy: np.ndarray, role: str) -> tuple[str, dict[str, Any]]:
    """A learned recipe's row and the table it belongs in: ``"suites"`` for a
    supervising role (:func:`supervising_row`), ``"controller"`` otherwise
    (:func:`controller_row`)."""
    if role in SUPERVISING:
        return "suites", supervising_row(runs, healthy, role)
    return "controller", controller_row(runs, healthy)


def add_controller_differences(results: dict[str, Any]) -> None:
    """Each learned controller against the analytic one (eq. 17; in this role the
    calibrated rule is the same controller, since the adaptive laws start at the
    kernel's alarm either way): per metric of ``PAIRED_CONTROL_METRICS`` its mean minus
    the analytic controller's on the same episodes (paired; episodes and seeds
    resampled) and the probability that one of its seeds does better (a higher return,
    a lower RMSE)."""
    from scara_fault.stats import difference_ci, improvement_probability

    for row in results.get("controller", {}).values():
        ref = row.get("analytic-adaptive")
        if ref is None:
            continue
        for name, r in row.items():
            if name in BASELINES:
                continue
            for key in PAIRED_CONTROL_METRICS:
                if f"{key}_values" not in r or f"{key}_values" not in ref:
                    continue
                x, y = np.array(r[f"{key}_values"]), np.array(ref[f"{key}_values"])
                r[f"{key}_minus_analytic"] = tuple(difference_ci(x, y))
                better = (x, y) if key == "return" else (-x, -y)  # lower RMSE is better
                r[f"{key}_improvement"] = tuple(improvement_probability(*better))


def _as_policy_dir(zip_path: Path, pkl_path: Path, tmp: Path) -> Path:
    """A checkpoint as the ``model.zip`` + ``vecnormalize.pkl`` pair load_policy reads,
    with the run's ``train.json`` (its ``history`` and ``prior``: a checkpoint of a
    residual recipe is scored with its analytic prior, as the final model is)."""
    d = tmp / zip_path.stem
    d.mkdir(parents=True, exist_ok=True)
    shutil.copy(zip_path, d / "model.zip")
    shutil.copy(pkl_path, d / "vecnormalize.pkl")
    shutil.copy(zip_path.parent.parent / "train.json", d / "train.json")
    return d / "model.zip"


def _curve_value(metrics: list[Any], healthy: np.ndarray, role: str) -> float:
    """The curve's y: the composite score (supervising roles) or the mean tracking return."""
    if role in SUPERVISING:
        return composite(np.array([m.score for m in metrics]), healthy)
    return float(np.mean([m.episode_return for m in metrics]))


@functools.cache
def validation_half(suite: str) -> Any:
    """Half (the even episodes) of ``suite``'s validation split: where curves and selection run."""
    from scara_fault.suites import get_suite

    full = get_suite(suite, split="validation")
    return dataclasses.replace(full, episodes=full.episodes[::2])


@functools.cache
def validation_baseline(suite: str, role: str) -> float:
    """The analytic counterpart's curve value on :func:`validation_half` (once per suite and role)."""
    half = validation_half(suite)
    return _curve_value(_guaranteed(half, role), _healthy_mask(half, role), role)


def validation_curve(paths: list[Path], m: dict[str, Any], tmp: Path) -> tuple[dict[int, list[float]], list[Path]]:
    """Every checkpoint of every seed on half (the even episodes) of the validation split
    of the suite the recipe trained in: the learning curve, and per seed the checkpoint
    that scored best there (the final model if it has no checkpoints)."""

    role, algo = m.get("role", "supervisor"), m.get("algo", "ppo")
    half = validation_half(m["suite"])
    healthy = _healthy_mask(half, role)
    curve: dict[int, list[float]] = {}
    best: list[Path] = []
    for p in paths:
        zips = sorted((p / "checkpoints").glob(f"{algo}_*_steps.zip"), key=lambda z: int(z.stem.split("_")[-2]))
        scored: list[tuple[float, Path]] = []
        for z in zips[1::2] if len(zips) > 10 else zips:  # at most ~15 points per run
            steps = int(z.stem.split("_")[-2])
            pol = _as_policy_dir(z, z.with_name(f"{algo}_vecnormalize_{steps}_steps.pkl"), tmp / p.name)
            value = _curve_value(_metrics(str(pol), half, role, m["history"], vecnormalize="load"), healthy, role)
            curve.setdefault(steps, []).append(value)
            scored.append((value, pol))
        best.append(max(scored, key=lambda t: t[0])[1] if scored else p / "model.zip")
    return curve, best


#: The fewest finished seeds a recipe is evaluated with (the protocol's >= 5 per recipe).
MIN_SEEDS = 5

#: What may differ between the seeds of one recipe: the seed and what training measured.
_PER_SEED = {"seed", "train_seconds", "selected", "kernel_build", "scara_fault_version"}


def _recipes(min_seeds: int = MIN_SEEDS) -> tuple[dict[str, list[Path]], dict[str, dict[str, Any]]]:
    """The finished runs (``model.zip`` and ``train.json``) by recipe. A recipe with
    fewer than ``min_seeds`` finished seeds is left out with a message (a row of a
    half-trained recipe would be read as the recipe's), and one whose seeds' records
    disagree on anything but the seed and the measured time is refused."""
    runs = sorted(p for p in ROOT.glob("*-s*") if (p / "model.zip").exists() and (p / "train.json").exists())
    recipes: dict[str, list[Path]] = {}
    for r in runs:
        recipes.setdefault(r.name.rsplit("-s", 1)[0], []).append(r)
    meta: dict[str, dict[str, Any]] = {}
    for name, paths in list(recipes.items()):
        if len(paths) < min_seeds:
            print(f"left out {name}: {len(paths)} finished seed(s), the protocol needs {min_seeds}", flush=True)
            del recipes[name]
            continue
        records = [json.loads((p / "train.json").read_text()) for p in paths]
        for p, rec in zip(paths[1:], records[1:], strict=True):
            keys = (set(rec) | set(records[0])) - _PER_SEED
            differ = sorted(k for k in keys if rec.get(k) != records[0].get(k))
            if differ:
                raise SystemExit(f"{p.name} and {paths[0].name} differ in {differ}: not one recipe")
        meta[name] = records[0]
    return recipes, meta


def evaluate_recipe(name: str, paths: list[Path], m: dict[str, Any]) -> dict[str, Any]:
    """One recipe: its validation curve and, on each test suite, the rows of its final
    models and of its validation-selected checkpoints."""
    from scara_fault.suites import get_suite

    role = m.get("role", "supervisor")
    out: dict[str, Any] = {"suites": {}, "controller": {}, "curves": {}}
    with tempfile.TemporaryDirectory() as tmpdir:
        # Learning curves and model selection on the validation split, never the test one.
        curve, best = validation_curve(paths, m, Path(tmpdir))
        out["curves"][name] = {
            "suite": m["suite"],
            "role": role,
            "analytic": validation_baseline(m["suite"], role),
            "points": {str(k): v for k, v in sorted(curve.items())},
        }
        info = {"role": role, "algo": m.get("algo", "ppo"), "timesteps": m["timesteps"]}
        for sid in SUITES:
            suite = get_suite(sid)
            healthy = _healthy_mask(suite, role)
            for label, files in ((name, [p / "model.zip" for p in paths]), (f"{name} (val-best)", best)):
                ms = [_metrics(str(f), suite, role, m["history"], vecnormalize="load") for f in files]
                table, row = recipe_row(ms, healthy, role)
                out[table].setdefault(sid, {})[label] = {**row, **info}
    return out


def evaluate_baselines(roles: set[str]) -> dict[str, Any]:
    """The analytic counterpart and NoFTC of every role, on every test suite."""
    from scara_fault.suites import get_suite

    out: dict[str, Any] = {"suites": {}, "controller": {}, "curves": {}}
    for sid in SUITES:
        suite = get_suite(sid)
        for role in sorted(roles):
            healthy = _healthy_mask(suite, role)
            for base in BASELINES:
                ms = [_guaranteed(suite, role) if base == "analytic-adaptive" else _metrics(base, suite, role, 1)]
                if role == "controller":
                    out["controller"].setdefault(sid, {})[base] = controller_row(ms, healthy)
                else:
                    key = base if role == "supervisor" else f"{base} ({role})"
                    out["suites"].setdefault(sid, {})[key] = {**supervising_row(ms, healthy, role), "role": role}
    return out


def add_paired_differences(results: dict[str, Any]) -> None:
    """Each supervising row against both classical baselines of its role (the analytic
    FTC with the guaranteed threshold and with the calibrated one): the composite
    minus theirs on the same episodes (paired; episodes and seeds resampled,
    :func:`scara_fault.stats.difference_ci`) and the probability that one of its seeds
    beats the baseline (:func:`scara_fault.stats.improvement_probability`; the
    baselines are deterministic: one run each)."""
    from scara_fault.stats import difference_ci, improvement_probability

    for row in results["suites"].values():
        for name, r in row.items():
            role = r.get("role", "supervisor")
            if name.split(" (")[0] in BASELINES or "scores" not in r:
                continue
            healthy = np.array(r["healthy"])
            x = np.array(r["scores"])
            for base, key in (("analytic-adaptive", "guaranteed"), ("analytic-calibrated", "calibrated")):
                ref = row.get(base if role == "supervisor" else f"{base} ({role})")
                if ref is None or "scores" not in ref:
                    continue
                y = np.array(ref["scores"])
                r[f"minus_{key}"] = tuple(difference_ci(x, y, healthy))
                r[f"improvement_over_{key}"] = tuple(improvement_probability(x, y, healthy))


def _merge(results: dict[str, Any], part: dict[str, Any]) -> None:
    """Add the rows and curves of one evaluated part (a recipe, the baselines) to ``results``."""
    for key in ("suites", "controller"):
        for sid, rows in part[key].items():
            results[key].setdefault(sid, {}).update(rows)
    results["curves"].update(part["curves"])


def cmd_evaluate(args: argparse.Namespace) -> None:
    """Evaluate the recipes without a cached result (``runs/rl/eval/<recipe>.json``;
    ``--only`` re-evaluates the named ones, and only them: several can run side by
    side), then, unless ``--only`` was given, the baselines and the report."""
    recipes, meta = _recipes(args.min_seeds)
    if not recipes:
        raise SystemExit(f"no recipe with {args.min_seeds} finished seeds under {ROOT}: run `train` first")
    cache = ROOT / "eval"
    cache.mkdir(exist_ok=True)
    unknown = sorted(set(args.only or ()) - set(recipes))
    if unknown:
        raise SystemExit(f"no runs of {unknown} under {ROOT}")
    todo = args.only or [n for n in recipes if not (cache / f"{n}.json").exists()]
    for name in todo:
        result = evaluate_recipe(name, recipes[name], meta[name])
        (cache / f"{name}.json").write_text(json.dumps(result) + "\n")
        print(f"evaluated {name}", flush=True)
    if args.only:
        return
    roles = {m.get("role", "supervisor") for m in meta.values()} | {"supervisor"}
    base_file = cache / "baselines.json"
    base = json.loads(base_file.read_text()) if base_file.exists() else {}
    if base.get("roles") != sorted(roles):
        base = {"roles": sorted(roles), **evaluate_baselines(roles)}
        base_file.write_text(json.dumps(base) + "\n")
    results: dict[str, Any] = {"suites": {}, "controller": {}, "curves": {}}
    for part in [base] + [json.loads((cache / f"{n}.json").read_text()) for n in recipes]:
        _merge(results, part)
    add_paired_differences(results)
    add_controller_differences(results)
    (ROOT / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    (ROOT / "results.md").write_text(markdown(results) + "\n")
    plot_curves(results, ROOT / "curve.png")
    plot_profiles(results, ROOT / "profiles.png")
    print(markdown(results))


# --- reports -----------------------------------------------------------------------


def _ci(c: Any, fmt: str = "{:.1f}") -> str:
    if c is None:
        return "-"
    return f"{fmt.format(c[0])} [{fmt.format(c[1])}, {fmt.format(c[2])}]"


def markdown(results: dict[str, Any]) -> str:
    """The results tables. Every CI resamples the shared test episodes and the seeds
    (:mod:`scara_fault.stats`); the IQM is rliable's, over runs; P(better) is the
    probability of improvement over a classical baseline (the fraction of seeds above it)."""
    rows = [
        "| suite | role | policy | runs | composite [95 % CI] | IQM over runs [95 % CI] "
        "| minus guaranteed, paired | minus calibrated, paired | P(better) than guaranteed / calibrated "
        "| isolation accuracy | per seed |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for sid, row in results["suites"].items():
        for name, r in row.items():
            seeds = ", ".join(f"{x:.1f}" for x in r.get("per_seed", [])) if r["runs"] > 1 else "-"
            acc = ", ".join(f"{x:.2f}" for x in r["isolation_accuracy"]) if "isolation_accuracy" in r else "-"
            rows.append(
                f"| {sid} | {r.get('role', 'supervisor')} | {name} | {r['runs']} | {_ci(r['composite'])} "
                f"| {_ci(r['iqm'])} | {_ci(r.get('minus_guaranteed'))} | {_ci(r.get('minus_calibrated'))} "
                f"| {_ci(r.get('improvement_over_guaranteed'), '{:.2f}')} / "
                f"{_ci(r.get('improvement_over_calibrated'), '{:.2f}')} | {acc} | {seeds} |"
            )
    if any(results.get("controller", {}).values()):
        rows += [
            "",
            "| suite | controller | runs | post-fault RMSE q1 (rad) | q2 (rad) | q3 (m) "
            "| healthy RMSE q1 (rad) | mean return | return minus eq. 17, paired | P(better return) than eq. 17 "
            "| post-fault RMSE q1 / q2 / q3 minus eq. 17, paired | diverged |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for sid, row in results["controller"].items():
            for name, r in row.items():
                rmse_diff = " / ".join(_ci(r.get(f"rmse_q{j}_minus_analytic"), "{:+.4f}") for j in (1, 2, 3))
                rows.append(
                    f"| {sid} | {name} | {r['runs']} | {_ci(r['rmse_q1'], '{:.4f}')} | {_ci(r['rmse_q2'], '{:.4f}')} "
                    f"| {_ci(r['rmse_q3'], '{:.4f}')} | {_ci(r['healthy_rmse_q1'], '{:.5f}')} "
                    f"| {_ci(r['return'])} | {_ci(r.get('return_minus_analytic'), '{:+.1f}')} "
                    f"| {_ci(r.get('return_improvement'), '{:.2f}')} "
                    f"| {rmse_diff if 'rmse_q1_minus_analytic' in r else '-'} | {', '.join(map(str, r['diverged']))} |"
                )
    return "\n".join(rows)


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        return None
    return plt


def plot_curves(results: dict[str, Any], path: Path) -> None:
    plt = _pyplot()
    if plt is None or not results["curves"]:
        return
    panels = sorted({(c.get("role", "supervisor") in SUPERVISING, c["suite"]) for c in results["curves"].values()})
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 3.6), squeeze=False)
    for ax, (supervising, sid) in zip(axes[0], panels, strict=True):
        curves = {
            name: c
            for name, c in results["curves"].items()
            if c["suite"] == sid and (c.get("role", "supervisor") in SUPERVISING) == supervising
        }
        for name, c in curves.items():
            steps = np.array([int(k) for k in c["points"]])
            vals = [np.array(v) for v in c["points"].values()]
            ax.plot(steps, [v.mean() for v in vals], label=f"{name} (mean of {len(vals[-1])} seeds)")
            ax.fill_between(steps, [v.min() for v in vals], [v.max() for v in vals], alpha=0.25)
        for role in sorted({c.get("role", "supervisor") for c in curves.values()}):
            base = next(c["analytic"] for c in curves.values() if c.get("role", "supervisor") == role)
            ax.axhline(base, ls="--", color="k" if role != "isolator" else "grey", label=f"analytic FTC ({role})")
        ax.set_title(f"half of {sid}, validation split (band: min-max over seeds)", fontsize=9)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("composite score" if supervising else "mean tracking return")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def plot_profiles(results: dict[str, Any], path: Path, top: int = 4) -> None:
    """rliable performance profiles: the fraction of faulty episodes (pooled over runs)
    scoring above tau, with its stratified-bootstrap band, per suite; the ``top``
    supervising recipes by composite score and the baselines of their roles."""
    plt = _pyplot()
    try:
        from rliable import library as rly
        from rliable import plot_utils
    except ImportError:
        print("rliable missing: no profiles.png")
        return
    if plt is None:
        return
    taus = np.linspace(0.0, 100.0, 101)
    fig, axes = plt.subplots(1, len(results["suites"]), figsize=(6 * len(results["suites"]), 4.2), squeeze=False)
    for ax, (sid, row) in zip(axes[0], results["suites"].items(), strict=True):
        recipes = sorted(
            (n for n, r in row.items() if r["runs"] > 1),
            key=lambda n: row[n]["composite"][0],
            reverse=True,
        )[:top]
        # The baselines of the roles the recipes shown have (the supervisor's without any).
        roles = {row[n].get("role", "supervisor") for n in recipes} or {"supervisor"}
        own = {b if r == "supervisor" else f"{b} ({r})" for b in BASELINES for r in roles}
        names = [n for n in row if n in own or n in recipes]
        scores = {n: np.array(row[n]["scores"])[:, ~np.array(row[n]["healthy"])] for n in names}
        profiles, cis = rly.create_performance_profile(scores, taus, reps=500)
        plot_utils.plot_performance_profiles(
            profiles,
            taus,
            performance_profile_cis=cis,
            xlabel=r"episode score $\tau$",
            ylabel="fraction of faulty episodes > tau",
            labelsize="medium",
            ticklabelsize="small",
            ax=ax,
            legend=False,
        )
        ax.legend(fontsize=7, loc="upper right")
        ax.set_title(f"{sid} (band: bootstrap 95 % CI over runs)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def cmd_rescore(args: argparse.Namespace) -> None:
    """The committed final models of a results folder (``<results>/models/<recipe>-s<seed>.npz``,
    each with its ``train/<recipe>-s<seed>.json``) and both classical baselines scored
    again on the test suites with the installed kernel, with the same statistics as
    ``evaluate``; writes ``<results>/rescored.md`` and ``rescored.json.gz`` (the
    folder's ``results.json.gz`` stays the record of the kernel that trained the
    models). The validation-selected checkpoints are not committed, so their rows are
    not re-scored."""
    import gzip

    from scara_fault import __version__
    from scara_fault.suites import get_suite

    src = Path(args.results)
    recipes: dict[str, list[Path]] = {}
    for path in sorted(src.glob("models/*-s*.npz"), key=lambda q: int(q.stem.rsplit("-s", 1)[1])):
        recipes.setdefault(path.stem.rsplit("-s", 1)[0], []).append(path)
    if not recipes:
        raise SystemExit(f"no <recipe>-s<seed>.npz under {src / 'models'}")
    metas: dict[str, dict[str, Any]] = {}
    for name, files in recipes.items():
        meta = [json.loads((src / "train" / f"{f.stem}.json").read_text()) for f in files]
        role, history = meta[0].get("role", "supervisor"), meta[0]["history"]
        if any((m.get("role", "supervisor"), m["history"]) != (role, history) for m in meta):
            raise SystemExit(f"{name}: rescore needs one role and history per recipe")
        metas[name] = meta[0]
    results: dict[str, Any] = {"suites": {}, "controller": {}, "curves": {}, "scara_fault_version": __version__}
    # The baselines of every role a recipe has (their rows are what the differences pair with).
    _merge(results, evaluate_baselines({m.get("role", "supervisor") for m in metas.values()} | {"supervisor"}))
    for name, files in recipes.items():
        m = metas[name]
        role = m.get("role", "supervisor")
        info = {"role": role, "algo": m.get("algo", "ppo"), "timesteps": m["timesteps"]}
        for sid in SUITES:
            suite = get_suite(sid)
            ms = [_metrics(str(f), suite, role, m["history"]) for f in files]
            table, row = recipe_row(ms, _healthy_mask(suite, role), role)
            results[table][sid][name] = {**row, **info}
        print(f"rescored {name} ({len(files)} seeds)", flush=True)
    add_paired_differences(results)
    add_controller_differences(results)
    (src / "rescored.json.gz").write_bytes(gzip.compress(json.dumps(results).encode(), mtime=0))
    report = markdown(results)
    (src / "rescored.md").write_text(f"Scored with scara-fault {__version__}.\n\n{report}\n")
    print(report)


def cmd_ship(args: argparse.Namespace) -> None:
    """Export the checkpoint of ``recipe`` that scored best on the validation split (over
    every seed) as a torch-free ``policy.npz`` in ``out``, with its ``train.json`` and
    what was selected. Reads the validation curve from ``runs/rl/eval/<recipe>.json``."""
    from scara_fault.mlp import export_sb3
    from scara_fault.registry import _load_sb3
    from scara_fault.train import export_record

    recipes, meta = _recipes()
    if args.recipe not in recipes:
        raise SystemExit(f"no recipe {args.recipe!r} with {MIN_SEEDS} finished seeds under {ROOT}")
    paths, m = recipes[args.recipe], meta[args.recipe]
    curve = json.loads((ROOT / "eval" / f"{args.recipe}.json").read_text())["curves"][args.recipe]["points"]
    value, steps, i = max((v, int(k), i) for k, vs in curve.items() for i, v in enumerate(vs))
    run, algo = paths[i], m.get("algo", "ppo")
    zip_path = run / "checkpoints" / f"{algo}_{steps}_steps.zip"
    with tempfile.TemporaryDirectory() as tmp:
        pair = _as_policy_dir(zip_path, zip_path.with_name(f"{algo}_vecnormalize_{steps}_steps.pkl"), Path(tmp))
        loaded = _load_sb3(pair, vecnormalize="load")  # the class from the zip's metadata, the statistics
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    own = json.loads((run / "train.json").read_text())  # the selected seed's provenance, not the first seed's
    extra = export_record(own["history"], own.get("prior"), own.get("observation", "diagnostic"))
    export_sb3(loaded.model, out / "policy.npz", own.get("role", "supervisor"), norm=loaded.norm, extra=extra)
    selected = {
        "run": run.name,
        "steps": steps,
        "validation": value,
        "on": f"half of {own['suite']}-validation",
        "seeds": [p.name for p in paths],
    }
    (out / "train.json").write_text(json.dumps({**own, "selected": selected}, indent=2) + "\n")
    print(f"wrote {out}/policy.npz: {run.name} at {steps} steps ({value:.2f} on validation)")


def main() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", default="runs/rl", help="the folder of the runs (train writes, evaluate and ship read)")
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("--seed", type=int, action="append", required=True)
    t.add_argument("--role", default="supervisor", choices=("supervisor", "isolator", "controller"))
    t.add_argument("--algo", default="ppo", help="ppo, recurrent-ppo, dqn (supervisor), sac, td3 (controller)")
    t.add_argument("--timesteps", type=int, default=1_000_000)
    t.add_argument("--history", type=int, default=8)
    t.add_argument("--suite", default="standard-v3", help="the env configuration to train in")
    t.add_argument("--lr-schedule", default="constant", choices=("constant", "linear"))
    t.add_argument(
        "--prior",
        default=None,
        choices=("analytic",),
        help="a residual on the analytic FTC (supervisor: OR; controller: eq. 17 plus a small correction)",
    )
    t.add_argument("--initial-action-bias", type=float, default=None, help="isolator: the joints' initial logit")
    t.add_argument("--initial-log-std", type=float, default=None, help="controller: the Gaussian's initial log std")
    t.add_argument("--recipe", default="default", choices=("default", "fast"), help="PPO: scara_fault.train.RECIPES")
    t.add_argument(
        "--observation",
        default="diagnostic",
        choices=("diagnostic", "measurements", "measurements_and_errors"),
        help="measurements: RL alone (no residuals, thresholds or diagnosis; no prior)",
    )
    t.add_argument(
        "--isolator-action",
        default="multi_binary",
        choices=("multi_binary", "joint_set"),
        help="isolator: joint_set is one categorical over {none} and the 7 joint sets",
    )
    t.add_argument(
        "--reward",
        default=None,
        choices=("score", "isolation_score", "tracking"),
        help="default: score for the supervising roles, tracking for the controller",
    )
    t.add_argument("--checkpoint-every", type=int, default=None, help="default: timesteps / 10, at least 100k")
    t.set_defaults(func=cmd_train)
    e = sub.add_parser("evaluate")
    e.add_argument("--only", action="append", help="(re-)evaluate only this recipe (repeatable), without the report")
    e.add_argument(
        "--min-seeds", type=int, default=MIN_SEEDS, help=f"leave out recipes with fewer finished seeds ({MIN_SEEDS})"
    )
    e.set_defaults(func=cmd_evaluate)
    r = sub.add_parser("rescore", help="the committed final models and the baselines again, with this kernel")
    r.add_argument("--results", default="results/rl-v3", help="a folder with models/ and train/")
    r.set_defaults(func=cmd_rescore)
    sh = sub.add_parser(
        "ship", help="export a recipe's validation-best checkpoint (to python/scara_fault/models/NAME to ship it)"
    )
    sh.add_argument("recipe")
    sh.add_argument("out")
    sh.set_defaults(func=cmd_ship)
    args = p.parse_args()
    globals()["ROOT"] = Path(args.runs)  # every command reads the module's ROOT
    args.func(args)


if __name__ == "__main__":
    main()
