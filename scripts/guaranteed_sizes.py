"""The fault sizes the guaranteed thresholds promise to detect, per kind and joint, at
the median state of healthy episodes of an env configuration: what the v3 suites'
magnitude bands are relative to (``scara_fault.suites._GUARANTEED`` pins this script's
output for the ``standard`` and ``hard`` envs).

A sustained fault torque ``F`` on joint ``j`` crosses the torque bound once
``F > 2 bound_j / (1 - Ē_jj)`` (docs/theory.md, section 3); a position bias ``b``
crosses the kinematic threshold once ``b > 2 r_bar`` and a drift ``c`` once
``c > 2 L r_bar`` (L = 5 /s, section 4). A viscous coefficient needs ``F`` at the
median speed, an actuator gain loss ``F`` at the median torque. The kinds with no
size of that form (actuator_lock, actuator_saturation, sensor_stuck, sensor_noise)
have none. Healthy episodes are drawn from training-range seeds (7e6 + i), never a
suite's.

    python scripts/guaranteed_sizes.py            # both envs, as pinned
"""

from __future__ import annotations

import json
import sys

import numpy as np

import scara_fault  # noqa: F401
from scara_fault.evaluation import healthy_medians
from scara_fault.suites import HARD_ENV

ENVS = {"standard": {"preset": "randomized"}, "hard": dict(HARD_ENV)}
TORQUE_KINDS = ("coulomb", "stribeck", "misbalance", "actuator_bias")


def medians(env_kwargs: dict, episodes: int = 48, seed: int = 7_000_000) -> dict[str, np.ndarray]:
    return healthy_medians(env_kwargs, range(seed, seed + episodes))


def sizes(env_kwargs: dict) -> dict[str, list[float]]:
    h = medians(env_kwargs)
    f = 2 * h["torque"] / np.maximum(1e-9, 1 - h["e_diag"])
    r = 2 * h["kinematic"]
    out = {k: f for k in TORQUE_KINDS}
    out["viscous"] = f / h["speed"]
    out["actuator_gain"] = f / h["tau"]
    out["sensor_bias"] = r
    out["sensor_drift"] = 5.0 * r
    return {k: [float(f"{x:.3g}") for x in v] for k, v in sorted(out.items())}


def main() -> None:
    which = sys.argv[1:] or list(ENVS)
    print(json.dumps({name: sizes(ENVS[name]) for name in which}, indent=1))


if __name__ == "__main__":
    main()
