"""The plant's RK4 sub-steps under stiff friction, seen from Python: a strong Coulomb
fault keeps the true position and velocity consistent (the reproducer found on
standard-v3 validation), and a friction too stiff for the most sub-steps is refused
with a ValueError that names the joint and what to lower, never integrated wrongly."""

import gymnasium as gym
import numpy as np
import pytest

import scara_fault  # noqa: F401
from scara_fault.suites import get_suite


def test_the_standard_v3_reproducer_has_consistent_position_and_velocity():
    suite = get_suite("standard-v3", split="validation")
    (ep,) = [e for e in suite.episodes if e.seed == 2000401057]
    assert ep.faults[0]["kind"] == "coulomb" and ep.faults[0]["joint"] == 1
    env = gym.make("ScaraFault-v0", ground_truth=True, **{**suite.env_kwargs, "frame_skip": 1}, max_episode_steps=2400)
    env.reset(seed=ep.seed, options={"faults": list(ep.faults)})
    q, qd = [], []
    for _ in range(2400):
        _, _, term, trunc, info = env.step(0)
        q.append(info["q"].copy())
        qd.append(info["qd"].copy())
        if term or trunc:
            break
    q, qd = np.array(q), np.array(qd)
    dt = 1e-3
    # The window where the single-step RK4 had q2 rise at +1.0 mrad/s while q2' averaged -2.6.
    a, b = 2290, 2390
    rate = (q[b, 1] - q[a, 1]) / ((b - a) * dt)
    mean_velocity = 0.5 * (qd[a:b, 1] + qd[a + 1 : b + 1, 1]).mean()
    assert abs(rate - mean_velocity) < 1e-5, (rate, mean_velocity)


def test_a_friction_too_stiff_to_integrate_is_refused_naming_the_joint():
    env = gym.make("ScaraFault-v0", preset="randomized")
    # Gymnasium 1.4's PassiveEnvChecker marks its reset check done before the reset runs,
    # so after a first reset that raises, the first step fails inside the checker: the
    # refused reset is therefore not the first.
    env.reset(seed=0)
    fault = {"kind": "coulomb", "joint": 1, "magnitude": 1e5, "onset": 1.0}
    with pytest.raises(ValueError, match=r"friction on joint 2 is too stiff.*Coulomb"):
        env.reset(seed=0, options={"faults": [fault]})
    # A strong but integrable one runs and stays finite.
    env.reset(seed=0, options={"faults": [{**fault, "magnitude": 20.0}]})
    for _ in range(200):
        obs, *_ = env.step(0)
    assert np.isfinite(obs).all()
