"""The paper's scenario: AnalyticFTC vs NoFTC through ``gymnasium.make``.

Prints detection times and per-joint post-fault tracking RMSE for the paper's faults
(Section 4: viscous and Coulomb component faults, an actuator fault, and all three at
once), the adaptive-vs-fixed threshold comparison under modelling uncertainty, the
benchmark of the shipped PPO supervisor against the baselines on the ``standard`` and
``hard`` suites, and writes a figure laid out like the paper's Figs. 1-9 (residuals, position errors and
velocity errors of the three joints).

    python examples/demo.py --out out
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import matplotlib

import scara_fault
from scara_fault import PAPER_SCENARIOS, AnalyticFTC, NoFTC
from scara_fault.benchmark import BASELINES, markdown_table, run_benchmark
from scara_fault.evaluation import run_episode, threshold_comparison

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

JOINTS = ("q1", "q2", "q3")


def fmt_t(t: float | None) -> str:
    return "-" if t is None else f"{1000 * t:.0f} ms"


def scenario_table(seed: int) -> str:
    rows = [
        "| scenario | policy | alarm after onset | engaged after onset | RMSE q1 (rad) | RMSE q2 (rad) | RMSE q3 (m) |",
        "|---|---|---|---|---|---|---|",
    ]
    env = gym.make("ScaraFault-v0", preset="paper")
    for name, faults in PAPER_SCENARIOS.items():
        options = {"faults": faults}
        res = {}
        for label, policy in (("AnalyticFTC", AnalyticFTC(env)), ("NoFTC", NoFTC(env))):
            r = run_episode(env, policy, seed=seed, options=options)
            res[label] = r
            alarm = None if r.alarm_time is None else r.alarm_time - r.onset
            engage = None if r.engage_time is None else r.engage_time - r.onset
            rmse = " | ".join(f"{x:.2e}" for x in r.rmse_post)
            rows.append(f"| {name} | {label} | {fmt_t(alarm)} | {fmt_t(engage)} | {rmse} |")
        ratio = res["NoFTC"].rmse_post / res["AnalyticFTC"].rmse_post
        rows.append(f"| {name} | NoFTC / AnalyticFTC | | | " + " | ".join(f"{x:.1f}x" for x in ratio) + " |")
    env.close()
    return "\n".join(rows)


def figure(path: Path, seed: int) -> None:
    # One physics step per env step for smooth 1 ms curves.
    env = gym.make("ScaraFault-v0", preset="paper", frame_skip=1, max_episode_steps=5000)
    options = {"faults": PAPER_SCENARIOS["combined"]}
    traces = {
        label: run_episode(env, pol, seed=seed, options=options, record=True)
        for label, pol in (("AnalyticFTC", AnalyticFTC(env)), ("NoFTC", NoFTC(env)))
    }
    env.close()
    fig, axes = plt.subplots(3, 3, figsize=(13, 9), sharex=True)
    rows = [
        ("residual", "residual e0 (rad/s, m/s)"),
        ("position_error", "position error (rad, m)"),
        ("velocity_error", "velocity error (rad/s, m/s)"),
    ]
    colors = {"AnalyticFTC": "tab:green", "NoFTC": "tab:red"}
    onsets = {f["joint"]: f["onset"] for f in PAPER_SCENARIOS["combined"]}
    for i, (key, ylabel) in enumerate(rows):
        for j in range(3):
            ax = axes[i, j]
            for label, r in traces.items():
                ax.plot(r.times, r.trace[key][:, j], color=colors[label], lw=1.0, label=label)
            if key == "residual":
                thr = traces["NoFTC"].trace["threshold"][:, j]
                ax.plot(traces["NoFTC"].times, thr, "k--", lw=0.8, label="adaptive threshold")
                ax.plot(traces["NoFTC"].times, -thr, "k--", lw=0.8)
            for t0 in onsets.values():
                ax.axvline(t0, color="grey", lw=0.6, ls=":")
            ax.set_title(f"Fig. {3 * i + j + 1}: {key.replace('_', ' ')} {j + 1}", fontsize=9)
            if j == 0:
                ax.set_ylabel(ylabel, fontsize=8)
            if i == 2:
                ax.set_xlabel("t (s)")
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    kinds = ", ".join(f"{f['kind']} on q{f['joint'] + 1} at {f['onset']} s" for f in PAPER_SCENARIOS["combined"])
    fig.suptitle(f"scara-fault paper preset, combined scenario ({kinds})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("out"), help="output folder (default: out)")
    parser.add_argument("--seed", type=int, default=0, help="episode seed (default: 0)")
    parser.add_argument("--episodes", type=int, default=300, help="episodes of the threshold study (default: 300)")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    print(f"scara-fault {scara_fault.__version__}: paper preset, AnalyticFTC (adaptive threshold) vs NoFTC\n")
    table = scenario_table(args.seed)
    print(table)
    print(
        f"\nAdaptive vs fixed threshold, randomized preset (modelling uncertainty), no accommodation, "
        f"{args.episodes} episodes, seeds 700000+:\n"
    )
    comparison = threshold_comparison(episodes=args.episodes, seed=700_000)
    print(comparison.table())
    print("\nDetection by fault kind (adaptive threshold, same episodes):\n")
    print(comparison.kind_table())
    policies = list(BASELINES)
    print("\nBenchmark on the standard and hard suites (value [95 % bootstrap CI]):\n")
    summaries, _ = run_benchmark(policies, ("standard", "hard"), plots=False)
    bench = markdown_table(summaries)
    print(bench)
    fig_path = args.out / "paper_figure.png"
    figure(fig_path, args.seed)
    report = args.out / "demo_results.md"
    parts = [
        "# scara-fault demo",
        table,
        comparison.table(),
        comparison.kind_table(),
        bench,
        "![figure](paper_figure.png)",
    ]
    report.write_text("\n\n".join(parts) + "\n")
    print(f"\nwrote {fig_path} and {report} in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
