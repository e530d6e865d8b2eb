"""Recompute the smaller figures quoted in the README (each printed with its source).

python examples/claims.py
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np

import scara_fault  # noqa: F401
from scara_fault import AnalyticFTC
from scara_fault.benchmark import evaluate, summarize
from scara_fault.evaluation import run_episode, threshold_comparison
from scara_fault.suites import get_suite


def h_after_20s(gain_h: float, joint: int, alpha: float) -> float:
    env = gym.make("ScaraFault-v0", preset="paper", gain_h=gain_h, max_episode_steps=2000)
    fault = {"kind": "actuator_gain", "joint": joint, "magnitude": alpha, "onset": 0.5}
    run_episode(env, AnalyticFTC(env), seed=0, options={"faults": [fault]})
    return float(env.unwrapped._info["h_estimate"][joint])


def main() -> None:
    print("H after 20 s (actuator-gain fault at 0.5 s, paper preset, engaged at detection):")
    for gain in (2.0, 50.0):
        for joint, alpha in ((2, 0.4), (0, 0.3)):
            print(
                f"  gain_h = {gain:>4}: joint {joint + 1}, alpha = {alpha}: H = {h_after_20s(gain, joint, alpha):.3f}"
            )

    print("\nAdaptive threshold with safety factor 1.0 vs the default 0.5 (300 episodes, seeds 50000+):")
    for safety in (1.0, 0.5):
        c = threshold_comparison(300, seed=50_000, threshold_safety=safety)
        det, fa = c.adaptive_detection_rate, c.adaptive_false_alarm_rate
        print(f"  safety {safety}: detection {det:.3f}, false alarms {fa:.3f}")

    print("\nHealthy standard-v1 episodes: return without engaging vs engaging at once (false alarm included):")
    std = get_suite("standard")
    healthy = dataclasses.replace(std, episodes=tuple(e for e in std.episodes if e.healthy))
    for pol in ("noftc", "analytic-fixed:0.000001"):
        r = np.mean([m.episode_return for m in evaluate(pol, healthy)])
        print(f"  {pol}: mean return {r:.1f}")

    print("\nAnalytic isolator, isolation accuracy [95 % CI]:")
    for suite in ("paper", "standard"):
        s = summarize(evaluate("analytic-adaptive", suite, role="isolator"))
        v, lo, hi = s.metrics["isolation_accuracy"]
        print(f"  {suite}: {v:.2f} [{lo:.2f}, {hi:.2f}]")


if __name__ == "__main__":
    main()
