"""How well *can* a category be told from the data? An upper bound for the isolation bank.

For every detected non-sensor fault of a suite split, this takes the exact fault torque
on the faulty joint (``info["true_fault_torque"]``: no noise, no model uncertainty, no
filtering) from the alarm to the end of the episode and fits it by least squares with
each category's models, as the bank's fits see them:

- actuator: ``[tau_j]``, ``[1]``, ``[tau_j, 1]`` (gain, bias, lock) on the commanded torque;
- component: ``[q'_j]``, ``[sgn q'_j]``, the Stribeck shape, ``[cos q_j]`` (``1`` on the
  prismatic joint) and ``[q'_j, sgn q'_j]``.

A category is named when its best model's relative residual is below ``ratio`` times the
other category's (the bank's rule, :data:`COMPARE_RATIO` in src/isolation.rs, compares
its two fits the same way). With ``--known-activity`` only the samples at which the fault
torque is nonzero are fitted: what a detector that knew when an intermittent or
region-activated fault is on could reach. Run with the analytic FTC as the supervisor.

    python scripts/isolation_limits.py --suite standard-v3 --split validation
"""

from __future__ import annotations

import argparse
import collections

import gymnasium as gym
import numpy as np

from scara_fault._core import FAULT_KIND_TABLE
from scara_fault.registry import load_policy
from scara_fault.suites import get_suite

RATIOS = (0.8, 0.5, 0.3)


def _rel_residual(x: np.ndarray, y: np.ndarray) -> float:
    theta, *_ = np.linalg.lstsq(x, y, rcond=None)
    r = y - x @ theta
    return float(np.sqrt(np.mean(r**2)) / max(np.sqrt(np.mean(y**2)), 1e-12))


def _episodes(suite: str, split: str) -> list[tuple[str, str, int, dict[str, np.ndarray]]]:
    """(kind, category, joint, per-frame arrays after the alarm) of each detected single
    non-sensor fault."""
    s = get_suite(suite, split=split)
    env = gym.make("ScaraFault-v0", **s.env_kwargs, ground_truth=True)
    _, policy = load_policy("analytic-adaptive", "supervisor", env=env)
    kinds = FAULT_KIND_TABLE
    out = []
    for ep in s.episodes:
        if len(ep.faults) != 1 or kinds[ep.faults[0]["kind"]]["class"] == "sensor":
            continue
        fault = ep.faults[0]
        obs, info = env.reset(seed=ep.seed, options={"faults": list(ep.faults)})
        rows: dict[str, list[np.ndarray]] = collections.defaultdict(list)
        done = False
        while not done:
            action, _ = policy.predict(obs, deterministic=True)
            obs, _, term, trunc, info = env.step(action)
            done = term or trunc
            for k in ("time", "true_fault_torque", "torque", "q", "qd"):
                rows[k].append(np.asarray(info[k], dtype=float))
        alarm, acted = float(info["alarm_time"]), float(info["fault_activation"][0])
        if not (np.isfinite(alarm) and np.isfinite(acted) and alarm >= acted):
            continue  # not a detected fault (missed, premature, or never acted)
        arrays = {k: np.array(v) for k, v in rows.items()}
        after = arrays["time"] >= alarm
        cat = kinds[fault["kind"]]["class"]
        out.append((fault["kind"], cat, int(fault["joint"]), {k: v[after] for k, v in arrays.items()}))
    env.close()
    return out


def _best(cat: str, j: int, a: dict[str, np.ndarray], mask: np.ndarray) -> float:
    f = a["true_fault_torque"][mask, j]
    tau, qd, q = a["torque"][mask, j], a["qd"][mask, j], a["q"][mask, j]
    one = np.ones_like(q)
    sgn = np.tanh(qd / 0.01)
    if cat == "actuator":
        models = [np.c_[tau], np.c_[one], np.c_[tau, one]]
    else:
        cos_q = np.cos(q) if j < 2 else one
        stribeck = (1 + 0.5 * np.exp(-((qd / 0.1) ** 2))) * sgn
        models = [np.c_[qd], np.c_[sgn], np.c_[stribeck], np.c_[cos_q], np.c_[qd, sgn]]
    return min(_rel_residual(x, f) for x in models)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--suite", default="standard-v3")
    ap.add_argument("--split", default="validation")
    ap.add_argument("--known-activity", action="store_true", help="fit only where the fault torque is nonzero")
    ap.add_argument("--ratio", type=float, default=0.5, help="the ratio of the per-kind table")
    args = ap.parse_args()
    eps = _episodes(args.suite, args.split)
    print(f"{args.suite} {args.split}: {len(eps)} detected single non-sensor faults")
    print("| ratio | correct | wrong | undecided |\n|---|---|---|---|")
    fits = []
    for kind, cat, j, a in eps:
        mask = np.abs(a["true_fault_torque"][:, j]) > 1e-9 if args.known_activity else np.ones(len(a["time"]), bool)
        if mask.sum() < 3:
            fits.append((kind, cat, np.inf, np.inf))
            continue
        fits.append((kind, cat, _best("actuator", j, a, mask), _best("component", j, a, mask)))

    def verdict(cat: str, ra: float, rc: float, ratio: float) -> str:
        named = "actuator" if ra < ratio * rc else "component" if rc < ratio * ra else None
        return "undecided" if named is None else "correct" if named == cat else "wrong"

    for ratio in RATIOS:
        tally = collections.Counter(verdict(cat, ra, rc, ratio) for _, cat, ra, rc in fits)
        n = max(len(fits), 1)
        print(f"| {ratio} | {tally['correct'] / n:.2f} | {tally['wrong'] / n:.2f} | {tally['undecided'] / n:.2f} |")
    per_kind: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for kind, cat, ra, rc in fits:
        per_kind[kind][verdict(cat, ra, rc, args.ratio)] += 1
    print(
        f"\nPer kind at ratio {args.ratio}:\n\n| kind | faults | correct | wrong | undecided |\n|---|---|---|---|---|"
    )
    for kind, t in sorted(per_kind.items()):
        n = sum(t.values())
        print(f"| {kind} | {n} | {t['correct'] / n:.2f} | {t['wrong'] / n:.2f} | {t['undecided'] / n:.2f} |")


if __name__ == "__main__":
    main()
