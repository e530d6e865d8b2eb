"""Settings outside the guaranteed threshold's premise are refused, and settings inside
it keep its promise (issue: holes in the threshold's promise)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import scara_fault  # noqa: F401
from scara_fault import ScaraFaultVectorEnv


@pytest.mark.parametrize("gamma", [(5.0, 40.0, 20.0), (20.0, 30.0, 20.0), (20.0, 20.000001, 20.0)])
def test_unequal_gains_on_the_coupled_joints_are_refused(gamma):
    with pytest.raises(ValueError, match=r"observer_gamma = \[.*\]: the first two gains must be equal"):
        gym.make("ScaraFault-v0", observer_gamma=gamma)
    with pytest.raises(ValueError, match="observer_gamma"):
        ScaraFaultVectorEnv(num_envs=2, observer_gamma=gamma)


@pytest.mark.parametrize("gamma", [(20.0, 20.0, 5.0), (40.0, 40.0, 20.0), (8.0, 8.0, 8.0)])
def test_equal_coupled_gains_keep_the_promise_in_healthy_noise_free_episodes(gamma):
    """A third gain of its own is fine (q3 is decoupled in M): no alarm in 64 healthy,
    noise-free randomized episodes (the unequal (5, 40, 20) alarmed in every one)."""
    env = ScaraFaultVectorEnv(
        num_envs=64,
        observer_gamma=gamma,
        healthy_prob=1.0,
        noise_q=0.0,
        noise_qd=0.0,
        autoreset_mode="disabled",
        ground_truth=True,
    )
    env.reset(seed=list(range(5000, 5064)))
    for _ in range(500):
        _, _, term, trunc, info = env.step(np.zeros(64, dtype=np.int64))
        if np.all(term | trunc):
            break
    assert not np.isfinite(info["alarm_time"]).any(), np.flatnonzero(np.isfinite(info["alarm_time"]))
