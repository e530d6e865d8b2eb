"""The ``scara-fault`` command: ``benchmark`` and ``train``."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from scara_fault.benchmark import BASELINES, markdown_table, run_benchmark
from scara_fault.layout import SUPERVISING_ROLES
from scara_fault.policies import PRIORS
from scara_fault.suites import SUITE_IDS, SUITES
from scara_fault.train import ALGO_ROLES


def _benchmark(args: argparse.Namespace) -> int:
    import time

    started = time.time()
    policies = args.policy or list(BASELINES)
    summaries, _ = run_benchmark(
        policies,
        args.suite or ["standard"],
        out=args.out,
        role=args.role,
        num_envs=args.num_envs,
        plots=not args.no_plots,
        progress=not args.quiet,
        vecnormalize=args.vecnormalize,
    )
    print(markdown_table(summaries))
    if args.out:
        from pathlib import Path

        # Plots only when they were drawn (without matplotlib the tables alone are written).
        pngs = sorted(p.name for p in Path(args.out).glob("*.png") if p.stat().st_mtime >= started - 1)
        print(f"\nwrote {args.out}/summary.md, summary.csv, episodes.csv" + (f" and {', '.join(pngs)}" if pngs else ""))
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    import json
    from dataclasses import replace
    from pathlib import Path

    from scara_fault.calibration import calibrate
    from scara_fault.suites import get_suite

    suite = get_suite(args.suite, split="validation")
    if args.set:
        kwargs = dict(suite.env_kwargs)
        for item in args.set:
            key, eq, value = item.partition("=")
            if not eq or not key:
                raise ValueError(
                    f"--set {item!r}: expected KEY=VALUE (VALUE as JSON, e.g. kp=25 or preset='\"paper\"')"
                )
            try:
                kwargs[key] = json.loads(value)
            except ValueError:
                kwargs[key] = value  # a bare word: a string
        suite = replace(suite, env_kwargs=kwargs)
    cal = calibrate(suite, target=args.target, margin=args.margin, num_envs=args.num_envs)
    text = cal.to_json()
    if args.out:
        Path(args.out).write_text(text)
        print(f"wrote {args.out}: use it as --policy analytic-calibrated:{args.out}")
    print(text, end="")
    return 0


def _train(args: argparse.Namespace) -> int:
    from scara_fault.train import train

    out = train(
        args.algo,
        role=args.role,
        timesteps=args.timesteps,
        seed=args.seed,
        num_envs=args.num_envs,
        out=args.out,
        preset=args.preset,
        tensorboard=not args.no_tensorboard,
        verbose=0 if args.quiet else 1,
        reward=args.reward,
        suite=args.suite,
        history=args.history,
        lr_schedule=args.lr_schedule,
        prior=args.prior,
        initial_action_bias=args.initial_action_bias,
        initial_log_std=args.initial_log_std,
        recipe=args.recipe,
        torch_threads=args.torch_threads,
    )
    print(f"wrote {out}/model.zip, policy.npz, vecnormalize.pkl, train.json, checkpoints/ and tb/")
    return 0


def _study(args: argparse.Namespace) -> int:
    from scara_fault.study import load_spec, run_study

    spec = load_spec(args.spec)
    status = run_study(
        spec,
        args.out,
        backend=args.backend,
        address=args.address,
        progress=not args.quiet,
        allow_code=args.allow_code,
    )
    for note in status.get("repaired", []):
        print(f"{args.out}: {note}", file=sys.stderr)
    eps = spec.study["episodes"]
    if status["status"] == "already complete":
        print(f"{args.out}: study already complete ({eps} episodes, {status['chunks']} chunks); nothing recomputed")
    else:
        rate = eps / status["seconds"] if status["seconds"] > 0 and status["computed"] == status["chunks"] else None
        extra = f", {rate:.0f} episodes/s" if rate else ""
        print(
            f"{args.out}: complete: {status['computed']} of {status['chunks']} chunks computed in "
            f"{status['seconds']:.1f} s{extra}"
        )
    return 0


def _examples(args: argparse.Namespace) -> int:
    import shutil
    from pathlib import Path

    from scara_fault.study import packaged_specs

    out = Path(args.out)
    (out / "studies").mkdir(parents=True, exist_ok=True)
    for name, path in sorted(packaged_specs().items()):
        target = out / "studies" / f"{name}.toml"
        if target.exists() and not args.force:
            print(f"{target} exists; kept (--force overwrites)")
            continue
        shutil.copyfile(path, target)
        print(f"wrote {target}")
    return 0


def _models(args: argparse.Namespace) -> int:
    from scara_fault.registry import packaged_models, policy_history, policy_observation, policy_prior, policy_role

    print("| name | role | history | prior | observation | file |")
    print("|---|---|---|---|---|---|")
    for name, path in packaged_models().items():
        row = [policy_role(name), policy_history(name), policy_prior(name) or "-", policy_observation(name), path]
        print(f"| {name} | " + " | ".join(str(x) for x in row) + " |")
    return 0


def _report(args: argparse.Namespace) -> int:
    from scara_fault.report import make_report

    print(f"wrote {make_report(args.dir)}")
    return 0


def _count(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is out of range: must be >= 1")
    return value


def _folder(text: str) -> str:
    """argparse type: a non-empty path."""
    if not text.strip():
        raise argparse.ArgumentTypeError("an empty path; name a folder")
    return text


def _version() -> str:
    """The version, the commit the kernel was built from and the native module's sha256
    (what a study records as the kernel build)."""
    from scara_fault import __version__, _core
    from scara_fault.study import kernel_build

    sha = kernel_build()[:12]
    return f"scara-fault {__version__} (kernel built from commit {_core.BUILD}, native module sha256 {sha})"


class _VersionAction(argparse.Action):
    """``--version``, computed only when asked (it hashes the native module)."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs: object) -> None:
        super().__init__(option_strings, dest, nargs=0, help=str(kwargs.get("help", "")))

    def __call__(self, parser: argparse.ArgumentParser, *args: object) -> None:
        print(_version())
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    """The ``scara-fault`` argument parser (the docs' CLI reference is generated from it)."""
    parser = argparse.ArgumentParser(prog="scara-fault", description="scara-fault: benchmark and train supervisors")
    parser.add_argument("--version", action=_VersionAction, help="show the version and the kernel's build, then exit")
    sub = parser.add_subparsers(dest="command", required=True)

    b = sub.add_parser("benchmark", help="evaluate policies on scenario suites")
    b.add_argument(
        "--policy",
        action="append",
        help=f"baseline ({', '.join(BASELINES)}, analytic-fixed:THR, analytic-calibrated:FILE), "
        "a packaged model (scara-fault models), "
        "a .zip/.npz model file or module:attribute; repeatable (default: the baselines)",
    )
    b.add_argument(
        "--suite",
        action="append",
        choices=SUITES + SUITE_IDS,
        metavar="SUITE",
        help=f"{', '.join(SUITES)} (the newest version) or a versioned id ({', '.join(SUITE_IDS)}); "
        "repeatable (default: standard)",
    )
    b.add_argument("--role", default="supervisor", choices=SUPERVISING_ROLES)
    b.add_argument("--out", default=None, type=_folder, help="folder for CSV, Markdown and plots")
    b.add_argument("--num-envs", type=_count, default=128)
    b.add_argument(
        "--vecnormalize",
        choices=("load", "ignore"),
        default=None,
        help="what to do with a vecnormalize.pkl next to a .zip policy: it is a pickle, which can run "
        "code, so it is never loaded unasked (default: refuse to run while one is there)",
    )
    b.add_argument("--no-plots", action="store_true")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=_benchmark)

    c = sub.add_parser(
        "calibrate",
        help="fit the calibrated analytic FTC's thresholds on a suite's validation split",
        description="Roll a suite's validation episodes out without accommodation and fit one threshold "
        "constant per residual family and joint to its healthy data (scara_fault.calibration): the rule "
        "then promises a false-alarm rate per healthy episode on that env's plant distribution.",
    )
    c.add_argument("--suite", required=True, choices=SUITES + SUITE_IDS, metavar="SUITE", help="the suite")
    c.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override an env argument of the suite (VALUE as JSON); repeatable",
    )
    c.add_argument(
        "--target",
        type=float,
        default=0.0,
        help="false-alarm rate to promise, in [0, 1) (default 0: the largest healthy value, the most conservative)",
    )
    c.add_argument("--margin", type=float, default=1.1, help="factor on the fitted constants, in [1, 10] (default 1.1)")
    c.add_argument("--num-envs", type=_count, default=128)
    c.add_argument("--out", default=None, type=_folder, help="the calibration file to write (JSON)")
    c.set_defaults(func=_calibrate)

    t = sub.add_parser("train", help="train an agent with stable-baselines3 (needs the train extra)")
    t.add_argument(
        "--algo",
        default="ppo",
        choices=list(ALGO_ROLES),
        help="; ".join(f"{a}: {', '.join(r)}" for a, r in ALGO_ROLES.items()),
    )
    t.add_argument("--role", default="supervisor", choices=list(ALGO_ROLES["ppo"]))
    t.add_argument("--timesteps", type=_count, default=200_000)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--num-envs", type=_count, default=None, help="sub-envs (default: the recipe's, 16 or 256)")
    t.add_argument(
        "--recipe",
        default="default",
        choices=("default", "fast"),
        help="PPO hyperparameters: default (16 envs x 256 steps, minibatch 256), fast (256 x 64, minibatch 4096)",
    )
    t.add_argument(
        "--torch-threads",
        type=_count,
        default=1,
        help="torch intra-op threads (default 1: more fight the kernel's threads on a small machine)",
    )
    t.add_argument("--preset", default="randomized", choices=("randomized", "paper"))
    t.add_argument(
        "--reward",
        default="tracking",
        choices=("tracking", "score"),
        help="score: the return is the benchmark's episode score, healthy and faulty episodes 50/50",
    )
    t.add_argument("--suite", default=None, help="train in this benchmark suite's env configuration (e.g. standard-v2)")
    t.add_argument("--history", type=_count, default=1, help="observe the last N observations (memory)")
    t.add_argument(
        "--prior",
        default=None,
        choices=list(PRIORS),
        help="a residual on the analytic FTC: a supervisor engages when the analytic FTC or the agent does; "
        "a controller adds a small learned correction to eq. 17's once the adaptive laws run",
    )
    t.add_argument("--lr-schedule", default="constant", choices=("constant", "linear"), help="PPO learning rate")
    t.add_argument(
        "--initial-action-bias",
        type=float,
        default=None,
        help="supervisor/isolator (PPO): initial engage logit (default -5: engage rarely at first; 0: p = 1/2)",
    )
    t.add_argument(
        "--initial-log-std",
        type=float,
        default=None,
        help="controller (PPO): initial log standard deviation of the Gaussian policy (default: SB3's 0)",
    )
    t.add_argument("--out", default="runs/supervisor", type=_folder)
    t.add_argument("--no-tensorboard", action="store_true")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=_train)

    st = sub.add_parser("study", help="run (or resume) a domain-randomised fault study from a TOML spec")
    st.add_argument("spec", help="the study spec (TOML), or the name of a packaged example (small, mass_mismatch)")
    st.add_argument("--out", required=True, type=_folder, help="results folder (Parquet chunks); rerun to resume")
    st.add_argument("--backend", default="local", choices=("local", "ray"))
    st.add_argument("--address", default=None, help="Ray cluster address (default: start a local instance)")
    st.add_argument(
        "--allow-code",
        action="store_true",
        help="let the spec run code: module:attribute policies (imported), .zip models and "
        'vecnormalize = "load" (unpickled); without it a spec may name baselines and .npz models only',
    )
    st.add_argument("--quiet", action="store_true")
    st.set_defaults(func=_study)

    ex = sub.add_parser("examples", help="copy the packaged example study specs into a folder")
    ex.add_argument("--out", default="scara-fault-examples", type=_folder)
    ex.add_argument("--force", action="store_true", help="overwrite existing files")
    ex.set_defaults(func=_examples)

    m = sub.add_parser("models", help="list the trained models shipped in the package (usable by name)")
    m.set_defaults(func=_models)

    r = sub.add_parser("report", help="tables and plots from a study folder")
    r.add_argument("dir")
    r.set_defaults(func=_report)

    return parser


def main(argv: Sequence[str] | None = None) -> int:
    import warnings

    warnings.formatwarning = lambda message, *args, **kwargs: f"scara-fault: warning: {message}\n"
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except (ValueError, TypeError, ImportError, RuntimeError) as exc:
        print(f"scara-fault {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a missing or read-only path, a full disk, an unreachable cluster
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        print(f"scara-fault {args.command}: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"scara-fault {args.command}: interrupted; {_interrupted(args)}", file=sys.stderr)
        return 130


def _interrupted(args: argparse.Namespace) -> str:
    """What an interrupted command leaves behind, truthfully."""
    from pathlib import Path

    if args.command == "study":
        chunks = Path(args.out) / "chunks"
        n = len(list(chunks.glob("chunk-*.parquet"))) if chunks.is_dir() else 0
        if n:
            return f"{n} chunk(s) are in {args.out} (verified on the next run); run the same command again to resume"
        return f"no chunk was completed; run the same command again to start over in {args.out}"
    if args.command == "train":
        return f"the checkpoints written so far are in {args.out}/checkpoints"
    return "no results were written"


if __name__ == "__main__":
    sys.exit(main())
