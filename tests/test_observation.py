"""``observation="measurements"`` ("RL alone"): the layout comes from the kernel, the
episodes, rewards and infos do not depend on it, the vector env equals the single env,
and everything that reads the diagnostic entries (the analytic FTC, its priors, the
kernel's native rules) refuses such an env instead of reading the wrong entries."""

import pickle

import gymnasium as gym
import numpy as np
import pytest

import scara_fault  # noqa: F401
from scara_fault import AnalyticFTC, ScaraFaultEnv, ScaraFaultVectorEnv
from scara_fault._core import ROLES, CoreEnv
from scara_fault.layout import OBSERVATIONS, obs_fields, obs_names, obs_slice
from scara_fault.policies import with_prior

RAW = ("measured_position", "measured_velocity", "reference_position", "reference_velocity")
DIAGNOSTIC_ONLY = ("residual", "threshold", "peak_ratio", "torque_residual", "isolated_joint", "h_estimate", "f_hat")


def _actions(role, t, n=None):
    shape = () if n is None else (n,)
    if role == "supervisor":
        return np.full(shape, int(t > 150), dtype=np.int64) if n else int(t > 150)
    if role == "isolator":
        a = np.array([t > 150, False, t > 200], dtype=np.int8)
        return np.tile(a, (n, 1)) if n else a
    a = np.array([0.1 * np.sin(0.1 * t), -0.05, 0.02], dtype=np.float32)
    return np.tile(a, (n, 1)) if n else a


@pytest.mark.parametrize("role", ["supervisor", "isolator", "controller"])
def test_the_layout_has_no_observer_entry_and_comes_from_the_kernel(role):
    assert OBSERVATIONS == ("diagnostic", "measurements", "measurements_and_errors")
    plus = [f.name for f in obs_fields(role, "measurements_and_errors")]
    assert [n for n in plus if n not in ("position_error", "velocity_error")] == [
        f.name for f in obs_fields(role, "measurements")
    ]
    names = [f.name for f in obs_fields(role, "measurements")]
    assert names[: len(RAW)] == list(RAW) and "commanded_torque" in names
    assert not set(names) & set(DIAGNOSTIC_ONLY)
    assert obs_fields(role) == obs_fields(role, "diagnostic")
    env = gym.make("ScaraFault-v0", role=role, observation="measurements", history=2)
    d = obs_fields(role, "measurements")[-1].stop
    assert env.observation_space.shape == (2 * d,) and len(obs_names(role, "measurements")) == d
    assert env.unwrapped.observation == "measurements" and env.unwrapped._core.observation == "measurements"
    assert ROLES[role]["observations"]["diagnostic"] == ROLES[role]["obs_fields"]
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    with pytest.raises(KeyError, match="'measurements' observation"):
        obs_slice(role, "residual", "measurements")
    assert "``measured_position``" in ScaraFaultEnv.__doc__ and "``observation``" in ScaraFaultEnv.__doc__


def test_bad_observations_name_the_parameter():
    for bad in ("raw", 1, None):
        with pytest.raises(ValueError, match="observation"):
            ScaraFaultEnv(observation=bad)
        with pytest.raises(ValueError, match="observation"):
            ScaraFaultVectorEnv(2, observation=bad)
    with pytest.raises(ValueError, match="observation.*diagnostic, measurements"):
        CoreEnv(observation="raw")


@pytest.mark.parametrize("role", ["supervisor", "isolator", "controller"])
def test_the_episodes_do_not_depend_on_what_the_agent_observes(role):
    """Same seed, same actions: rewards, terminations and every info value bit for bit;
    the diagnostic position error is the measurement entries' difference."""
    envs = {o: ScaraFaultEnv(role=role, observation=o) for o in OBSERVATIONS}
    obs = {o: e.reset(seed=11, options={"healthy": False})[0] for o, e in envs.items()}
    for t in range(260):
        out = {o: e.step(_actions(role, t)) for o, e in envs.items()}
        (od, rd, td, trd, infod), (om, rm, tm, trm, infom) = out["diagnostic"], out["measurements"]
        assert (rd, td, trd) == (rm, tm, trm)
        assert infod.keys() == infom.keys()
        for k in infod:
            np.testing.assert_array_equal(infod[k], infom[k], err_msg=k)
        mp, rp = (
            obs_slice(role, "measured_position", "measurements"),
            obs_slice(role, "reference_position", "measurements"),
        )
        np.testing.assert_array_equal(od[obs_slice(role, "position_error")], om[mp] - om[rp])
        oe, re_, *_ = out["measurements_and_errors"]
        assert re_ == rd
        for f in ("position_error", "velocity_error"):
            np.testing.assert_array_equal(oe[obs_slice(role, f, "measurements_and_errors")], od[obs_slice(role, f)])
        obs = {"diagnostic": od, "measurements": om}
    assert np.isfinite(obs["measurements"]).all()


@pytest.mark.parametrize("role", ["supervisor", "isolator", "controller"])
def test_the_vector_env_gives_the_single_envs_measurements(role):
    n, steps = 3, 120  # within one episode
    v = ScaraFaultVectorEnv(n, role=role, observation="measurements", history=3)
    vo, _ = v.reset(seed=[5, 6, 7])
    singles = [gym.make("ScaraFault-v0", role=role, observation="measurements", history=3) for _ in range(n)]
    so = [e.reset(seed=5 + i)[0] for i, e in enumerate(singles)]
    for t in range(steps):
        for i in range(n):
            np.testing.assert_array_equal(vo[i], so[i], err_msg=f"step {t}, sub-env {i}")
        vo, vr, _, _, _ = v.step(_actions(role, t, n))
        for i, e in enumerate(singles):
            so[i], r, *_ = e.step(_actions(role, t))
            assert r == vr[i]
    v.close()


def test_the_analytic_ftc_and_its_priors_refuse_a_measurement_env():
    for role in ("supervisor", "isolator", "controller"):
        env = ScaraFaultEnv(role=role, observation="measurements")
        with pytest.raises(ValueError, match="observation='diagnostic'"):
            AnalyticFTC(env)
    with pytest.raises(ValueError, match="observation='diagnostic'"):
        with_prior(lambda *a, **k: None, "analytic", "supervisor", ScaraFaultEnv(observation="measurements"))


def test_reconfiguring_keeps_the_observation_and_state_round_trips():
    v = ScaraFaultVectorEnv(2, observation="measurements", autoreset_mode="disabled")
    v.configure([{"role": "supervisor", "noise_q": 0.0}, None])  # the vector env's observation
    v.reset(seed=1)
    with pytest.raises(ValueError, match=r"configs\[1\]: cannot change the observation"):
        v.configure([None, {"observation": "diagnostic"}])
    v.close()
    env = ScaraFaultEnv(role="isolator", observation="measurements")
    env.reset(seed=2)
    env.step(np.array([0, 1, 0]))
    twin = pickle.loads(pickle.dumps(env))
    assert twin.observation == "measurements" and twin._core.observation == "measurements"
    a, b = env.step(np.array([1, 0, 0]))[0], twin.step(np.array([1, 0, 0]))[0]
    np.testing.assert_array_equal(a, b)
