"""scara-fault: a fault-tolerant-control RL environment on a Rust kernel.

``import scara_fault`` registers ``ScaraFault-v0`` with Gymnasium::

    import gymnasium as gym
    import scara_fault

    env = gym.make("ScaraFault-v0", preset="paper")
    policy = scara_fault.AnalyticFTC(env)
    obs, info = env.reset(seed=0)
    action, _ = policy.predict(obs)
"""

from __future__ import annotations

import gymnasium

from scara_fault._core import FAULT_KINDS, FAULT_PROFILES, PRESETS, ScaraArm, __version__
from scara_fault.env import ScaraFaultEnv
from scara_fault.policies import AnalyticFTC, NoFTC, RandomPolicy
from scara_fault.scenarios import PAPER_SCENARIOS
from scara_fault.vector import ScaraFaultVectorEnv

__all__ = [
    "FAULT_KINDS",
    "FAULT_PROFILES",
    "PAPER_SCENARIOS",
    "PRESETS",
    "AnalyticFTC",
    "NoFTC",
    "RandomPolicy",
    "ScaraArm",
    "ScaraFaultEnv",
    "ScaraFaultVectorEnv",
    "__version__",
]

ENV_ID = "ScaraFault-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENV_ID,
        entry_point="scara_fault.env:ScaraFaultEnv",
        vector_entry_point="scara_fault.vector:ScaraFaultVectorEnv",
        max_episode_steps=500,
    )
