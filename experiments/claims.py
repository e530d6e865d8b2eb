"""Recompute the fault-diagnosis figures quoted in the README and docs/theory.md (each
printed with its source).

python experiments/claims.py            # about 2 minutes on 2 cores
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np

import scara_fault  # noqa: F401
from scara_fault import AnalyticFTC
from scara_fault.benchmark import evaluate, summarize
from scara_fault.evaluation import healthy_medians, run_episode
from scara_fault.suites import get_suite
from scara_fault.vector import ScaraFaultVectorEnv

_BOXES = {
    "randomized": {},
    "small mass box (1 %, nothing else)": {
        "mass_mismatch": 0.01,
        "length_mismatch": 0.0,
        "payload": (0.0, 0.0),
        "friction_viscous": 0.0,
        "friction_coulomb": 0.0,
        "disturbance": 0.0,
    },
    "hard box": {"mass_mismatch": 0.1, "length_mismatch": 0.05, "disturbance": 0.5},
    "no friction, no disturbance": {"friction_viscous": 0.0, "friction_coulomb": 0.0, "disturbance": 0.0},
    # Its q3 sag at the default kp = 100 (0.069 m) exceeds the references' stop margin
    # (0.03 m), which the env refuses: kp3 = 250 keeps it at 0.027 m.
    "large box (30 % / 10 % / 0.2 kg, kp3 = 250)": {
        "mass_mismatch": 0.3,
        "length_mismatch": 0.1,
        "payload": (0.0, 0.2),
        "kp": (100.0, 100.0, 250.0),
    },
}


def healthy_alarms(episodes: int, seed: int, **kwargs: object) -> int:
    """Healthy episodes (NoFTC, 5 s) in which the kernel raised an alarm."""
    n = min(episodes, 256)
    env = ScaraFaultVectorEnv(n, preset="randomized", healthy_prob=1.0, ground_truth=True, **kwargs)
    alarms = 0
    for start in range(0, episodes, n):
        env.reset(seed=seed + start)
        for _ in range(500):
            env.step(np.zeros(n, dtype=np.int64))
        alarms += int(np.sum(np.isfinite(env.ground_truth()["alarm_time"])))
    env.close()
    return alarms


def h_after(kind: str, joint: int, magnitude: float, seconds: float = 20.0) -> float:
    env = gym.make("ScaraFault-v0", preset="paper", max_episode_steps=int(seconds * 100))
    fault = {"kind": kind, "joint": joint, "magnitude": magnitude, "onset": 0.5}
    run_episode(env, AnalyticFTC(env), seed=0, options={"faults": [fault]})
    return float(env.unwrapped.ground_truth()["h_estimate"][joint])


def healthy_thresholds(episodes: int = 48) -> dict[str, np.ndarray]:
    """Medians over healthy standard-v2 episodes (NoFTC) of the torque threshold, the
    diagonal coupling bound Ē_jj, the kinematic threshold, |q'| and |tau| per joint."""
    std = get_suite("standard-v2")
    return healthy_medians(std.env_kwargs, [e.seed for e in std.episodes if e.healthy][:episodes])


def main() -> None:
    print("Healthy noise-free episodes, true plant inside the assumed box, default settings")
    print("(ScaraFaultVectorEnv, healthy_prob=1, noise off, 5 s each):")
    total = 0
    for i, (name, box) in enumerate(_BOXES.items()):
        n = healthy_alarms(256, seed=3_000_000 + 10_000 * i, noise_q=0.0, noise_qd=0.0, **box)
        total += 256
        print(f"  {name}: {n} of 256 episodes raised an alarm")
    print(f"  ({total} episodes in all)")

    print("\nMeasurement noise (randomized preset, noise on), healthy episodes with an alarm:")
    for k in (6.0, 5.0):
        n = healthy_alarms(1024, seed=4_000_000, threshold_noise_sigmas=k)
        print(f"  noise factor k = {k:g}: {n} of 1024 (design: union bound 9e-5 per episode for k = 6)")
    n = healthy_alarms(1024, seed=4_000_000, threshold_safety=0.5)
    print(f"  safety factor 0.5 (the bound halved, guarantee given up): {n} of 1024")

    print("\nSafety factor on standard-v2 (analytic-adaptive): detection / false alarm (healthy)")
    std = get_suite("standard-v2")
    for safety in (1.0, 0.5):
        suite = dataclasses.replace(std, env_kwargs={**std.env_kwargs, "threshold_safety": safety})
        m = summarize(evaluate("analytic-adaptive", suite)).metrics
        print(f"  safety {safety}: detection {m['detection_rate'][0]:.3f}, false alarms {m['false_alarm_rate'][0]:.3f}")

    print("\nHealthy standard-v2 episodes: mean return without engaging vs engaging at once (false alarm included):")
    healthy = dataclasses.replace(std, episodes=tuple(e for e in std.episodes if e.healthy))
    for pol in ("noftc", "analytic-fixed:0.000001"):
        r = np.mean([m.episode_return for m in evaluate(pol, healthy)])
        print(f"  {pol}: {r:.1f}")

    print("\nH after 20 s (paper preset, AnalyticFTC engages at detection, laws follow the diagnosis):")
    for kind, joint, mag in (
        ("actuator_gain", 2, 0.4),
        ("actuator_gain", 0, 0.3),
        ("viscous", 0, 4.0),
        ("viscous", 1, 4.0),
        ("coulomb", 2, 2.0),
    ):
        print(f"  {kind} {mag} on q{joint + 1}: H = {h_after(kind, joint, mag):.3f}")

    print("\nWhat the thresholds guarantee to detect, at the median state of healthy standard-v2 episodes")
    print("(docs/theory.md: a sustained fault torque F on joint j crosses the torque bound once")
    print("F > 2 bound_j / (1 - Ē_jj); a position bias b crosses the kinematic threshold once b > 2 r_bar,")
    print("a drift c once c > 2 L r_bar, L = 5 /s):")
    h = healthy_thresholds()
    f = 2 * h["torque"] / np.maximum(1e-9, 1 - h["e_diag"])
    r = 2 * h["kinematic"]
    print("| quantity | q1 | q2 | q3 |")
    print("|---|---|---|---|")
    print("| median torque bound (N m, N m, N) | " + " | ".join(f"{x:.2f}" for x in h["torque"]) + " |")
    print("| median Ē_jj | " + " | ".join(f"{x:.2f}" for x in h["e_diag"]) + " |")
    print("| guaranteed fault torque F (N m, N m, N) | " + " | ".join(f"{x:.2f}" for x in f) + " |")
    print(
        "| coulomb, stribeck, actuator_bias, misbalance on q3: magnitude | " + " | ".join(f"{x:.2f}" for x in f) + " |"
    )
    print("| viscous: magnitude at the median speed | " + " | ".join(f"{x:.1f}" for x in f / h["speed"]) + " |")
    print("| actuator_gain: magnitude at the median torque | " + " | ".join(f"{x:.2f}" for x in f / h["tau"]) + " |")
    print("| median kinematic threshold (rad, rad, m) | " + " | ".join(f"{x:.1e}" for x in h["kinematic"]) + " |")
    print("| sensor_bias: magnitude | " + " | ".join(f"{x:.1e}" for x in r) + " |")
    print("| sensor_drift: magnitude (per s) | " + " | ".join(f"{x:.1e}" for x in 5.0 * r) + " |")


if __name__ == "__main__":
    main()
