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


@pytest.mark.parametrize(
    ("kw", "need"),
    [
        ({"kp": 10, "kd": 6}, 49.0),  # the reproducer: alarmed at 1.933 s as q3 hit its stop
        ({"kp": 25}, 49.0),
        ({"mass_mismatch": 0.3, "length_mismatch": 0.1, "payload": (0.0, 0.2)}, 228.7),  # claims.py's large box
        ({**scara_fault.HARD_ENV, "kp": 50}, 65.3),
    ],
)
def test_gains_whose_gravity_sag_reaches_the_stop_margin_are_refused(kw, need):
    with pytest.raises(ValueError, match=r"kp\[2\] = .*static gravity sag of q3.*use kp\[2\] >= ([0-9.]+)") as exc:
        gym.make("ScaraFault-v0", **kw)
    assert float(str(exc.value).split("kp[2] >= ")[1].split()[0]) == pytest.approx(need, abs=0.1)
    with pytest.raises(ValueError, match="gravity sag"):
        ScaraFaultVectorEnv(num_envs=2, **kw)


def test_the_exact_model_accepts_any_gain_and_the_defaults_are_inside():
    gym.make("ScaraFault-v0", preset="paper", kp=10, kd=6).reset(seed=0)
    gym.make("ScaraFault-v0", **scara_fault.HARD_ENV).reset(seed=0)
    gym.make("ScaraFault-v0", kp=(100, 100, 50)).reset(seed=0)


@pytest.mark.parametrize("box", [{}, dict(scara_fault.HARD_ENV)])
def test_at_the_smallest_accepted_gain_healthy_episodes_stay_off_the_stops(box):
    """Measured at the edge of what is accepted (the sag check is a necessary condition;
    the reference's acceleration and the disturbance add to it): 48 healthy noise-free
    episodes each, q3 never at a stop, no alarm."""
    kp3 = 50.0 if not box else 66.0
    kw = {**box, "healthy_prob": 1.0, "noise_q": 0.0, "noise_qd": 0.0, "kp": (100.0, 100.0, kp3)}
    env = gym.make("ScaraFault-v0", ground_truth=True, **kw)
    for i in range(48):
        env.reset(seed=9_100_000 + i)
        for _ in range(500):
            _, _, term, trunc, info = env.step(0)
            assert 0.0 < info["q"][2] < info["plant_l"][2], (i, info["time"])
            if term or trunc:
                break
        assert not np.isfinite(info["alarm_time"]), i


def test_the_discretisation_margin_is_measured_and_scales_with_dt_squared():
    """docs/theory.md, section 9: with the exact model and no noise the velocity
    residual is the discretisation error alone; it scales as dt^2 and the 0.005 rad/s
    floor covers it at every accepted dt (up to 10 ms) with margin."""
    from scara_fault.layout import obs_slice

    peaks = {}
    for dt in (5e-4, 1e-3, 1e-2):
        env = ScaraFaultVectorEnv(
            num_envs=16,
            preset="paper",
            healthy_prob=1.0,
            dt=dt,
            frame_skip=max(1, round(0.01 / dt)),
            threshold_floor=1e-9,
            random_reference=True,
            autoreset_mode="disabled",
            max_episode_steps=500,
        )
        obs, _ = env.reset(seed=list(range(200, 216)))
        m = 0.0
        for k in range(500):
            obs, *_ = env.step(np.zeros(16, dtype=np.int64))
            if k > 5:  # after the initial offset has decayed
                m = max(m, float(obs[:, obs_slice("supervisor", "peak_residual")].max()))
        peaks[dt] = m
    assert 2.5 < peaks[1e-3] / peaks[5e-4] < 6.0 and 60 < peaks[1e-2] / peaks[1e-3] < 140
    assert peaks[1e-3] < 0.005 / 100 and peaks[1e-2] < 0.005 / 2


def test_the_mismatch_keys_act_plant_excess_widens_the_true_plant_and_quantization_the_readings():
    """The mismatch suite's two keys (outside the thresholds' premise) do what they say:
    true masses leave the assumed +-5 % box only with plant_excess > 1, and quantised
    readings change the observations of the same seed."""

    def mass_dev(**kw):
        env = gym.make("ScaraFault-v0", healthy_prob=1.0, ground_truth=True, **kw)
        devs = []
        for seed in range(200):
            _, info = env.reset(seed=seed)
            devs.append(abs(info["plant_m"][0] / 1.0 - 1.0))  # m1's nominal is 1 kg
        return max(devs)

    assert mass_dev() <= 0.05 < mass_dev(plant_excess=2.0) <= 0.10
    plain = gym.make("ScaraFault-v0")
    quant = gym.make("ScaraFault-v0", quantization=5e-4)
    a, _ = plain.reset(seed=3)
    b, _ = quant.reset(seed=3)
    for _ in range(20):
        a, *_ = plain.step(0)
        b, *_ = quant.step(0)
    assert not np.array_equal(a, b)
    with pytest.raises(ValueError, match="quantization"):
        gym.make("ScaraFault-v0", quantization=0.2)
    with pytest.raises(ValueError, match="plant_excess"):
        gym.make("ScaraFault-v0", plant_excess=0.5)
