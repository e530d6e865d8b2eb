"""scara-fault: a fault-tolerant-control RL environment on a Rust kernel.

``import scara_fault`` registers ``ScaraFault-v0`` with Gymnasium:

    import gymnasium as gym
    import scara_fault

    env = gym.make("ScaraFault-v0", preset="paper")
    policy = scara_fault.AnalyticFTC(env)
    obs, info = env.reset(seed=0)
    action, _ = policy.predict(obs)
"""

from __future__ import annotations

import gymnasium

from scara_fault._core import FAULT_KINDS, FAULT_PROFILES, ISOLATED_CATEGORIES, PRESETS, ScaraArm, __version__
from scara_fault.env import ScaraFaultEnv, decode_faults
from scara_fault.policies import AnalyticFTC, AnalyticOr, AnalyticPlus, NoFTC, RandomPolicy
from scara_fault.registry import load_policy, packaged_models
from scara_fault.scenarios import PAPER_SCENARIOS
from scara_fault.suites import HARD_ENV
from scara_fault.vector import ScaraFaultVectorEnv

__all__ = [
    "ENV_IDS",
    "FAULT_KINDS",
    "FAULT_PROFILES",
    "ISOLATED_CATEGORIES",
    "PAPER_SCENARIOS",
    "PRESETS",
    "AnalyticFTC",
    "AnalyticOr",
    "AnalyticPlus",
    "NoFTC",
    "RandomPolicy",
    "ScaraArm",
    "ScaraFaultEnv",
    "ScaraFaultVectorEnv",
    "__version__",
    "decode_faults",
    "load_policy",
    "packaged_models",
]

ENV_ID = "ScaraFault-v0"

ENV_IDS: dict[str, dict[str, object]] = {
    ENV_ID: {},
    "ScaraFaultIsolator-v0": {"role": "isolator"},
    "ScaraFaultIsolatorMD-v0": {"role": "isolator", "isolator_action": "multi_discrete"},
    "ScaraFaultController-v0": {"role": "controller"},
    "ScaraFaultPaper-v0": {"preset": "paper"},
    "ScaraFaultHard-v0": dict(HARD_ENV),
}
"""Every registered id and the keyword arguments it bakes in, for clients that take only
an id (CleanRL's ``--env-id``, RLlib and TorchRL strings); ``gym.make(id, **kw)``
overrides them."""

for _id, _kwargs in ENV_IDS.items():
    if _id not in gymnasium.registry:
        gymnasium.register(
            id=_id,
            entry_point="scara_fault.env:ScaraFaultEnv",
            vector_entry_point="scara_fault.vector:ScaraFaultVectorEnv",
            max_episode_steps=500,
            kwargs=dict(_kwargs),
        )
