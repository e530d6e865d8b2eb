"""Draw the frame of the docs' environment page (docs/env_frame.png): ScaraFault-v0's
``render_mode="rgb_array"`` after 1.5 s of the paper's combined fault scenario.

    python scripts/env_frame.py [--out docs/env_frame.png]
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import matplotlib.pyplot as plt

import scara_fault


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="docs/env_frame.png")
    args = p.parse_args()
    env = gym.make("ScaraFault-v0", preset="paper", render_mode="rgb_array")
    policy = scara_fault.AnalyticFTC(env)
    obs, _ = env.reset(seed=0, options={"faults": scara_fault.PAPER_SCENARIOS["combined"]})
    for _ in range(150):
        action, _ = policy.predict(obs, deterministic=True)
        obs, *_ = env.step(action)
    plt.imsave(args.out, env.render())
    env.close()
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
