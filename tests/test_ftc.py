"""The analytic FTC measurably works, through gymnasium.make."""

import functools

import gymnasium as gym
import numpy as np
import pytest

from scara_fault import AnalyticFTC, NoFTC
from scara_fault.evaluation import run_episode, threshold_comparison

make = functools.partial(gym.make, "ScaraFault-v0")

MAGNITUDE = {"viscous": 4.0, "coulomb": 2.0, "actuator_gain": 0.5}


@pytest.mark.parametrize("kind", ["viscous", "coulomb", "actuator_gain"])
@pytest.mark.parametrize("joint", [0, 1, 2])
def test_paper_faults_detected_within_50ms_and_rmse_cut_5x(kind, joint):
    env = make(preset="paper")
    options = {"faults": [{"kind": kind, "joint": joint, "magnitude": MAGNITUDE[kind], "onset": 1.0}]}
    ftc = run_episode(env, AnalyticFTC(env), seed=0, options=options)
    noftc = run_episode(env, NoFTC(env), seed=0, options=options)
    assert ftc.detection_delay is not None and 0.0 <= ftc.detection_delay <= 0.05, ftc
    assert not ftc.false_alarm and noftc.engage_time is None
    ratio = noftc.rmse_post[joint] / ftc.rmse_post[joint]
    assert ratio >= 5.0, (ratio, ftc.rmse_post, noftc.rmse_post)
    total = np.sqrt(np.sum(noftc.rmse_post**2)) / np.sqrt(np.sum(ftc.rmse_post**2))
    assert total >= 5.0


def test_fixed_threshold_analytic_ftc_also_detects():
    env = make(preset="paper")
    options = {"faults": [{"kind": "viscous", "joint": 1, "magnitude": 4.0, "onset": 1.5}]}
    r = run_episode(env, AnalyticFTC(env, threshold="fixed"), seed=1, options=options)
    assert r.detection_delay is not None and r.detection_delay <= 0.05


def test_paper_preset_healthy_episodes_raise_no_alarm():
    env = make(preset="paper")
    for seed in range(5):
        r = run_episode(env, AnalyticFTC(env), seed=seed, options={"healthy": True})
        assert r.alarm_time is None and r.engage_time is None


def test_kernel_alarm_is_free_of_false_alarms_and_beats_the_best_fixed_threshold():
    # Evaluation seeds 700000+ are disjoint from the 10000-series used while tuning.
    c = threshold_comparison(episodes=150, seed=700_000)
    print("\n" + c.table())
    assert c.faulty > 80 and c.healthy > 20
    assert c.kernel_false_alarm_rate == 0.0 and c.kernel_premature_rate == 0.0, c.table()
    # The torque and kinematic residuals add what the velocity residual misses ...
    assert c.kernel_detection_rate > c.adaptive_detection_rate + 0.1, c.table()
    # ... and beat even the fixed velocity threshold tuned on these very episodes.
    assert c.kernel_detection_rate > c.matched_detection_rate, c.table()
    by_kind = c.detection_by_kind()
    for kind in ("sensor_bias", "sensor_drift"):
        assert by_kind[kind][0] >= 0.9, c.kind_table()


def test_analytic_ftc_isolates_the_faulty_joint():
    env = make(preset="paper", role="isolator")
    for joint in range(3):
        options = {"faults": [{"kind": "viscous", "joint": joint, "magnitude": 4.0, "onset": 1.0}]}
        r = run_episode(env, AnalyticFTC(env), seed=0, options=options)
        info = env.unwrapped.ground_truth()
        assert r.detection_delay is not None and r.detection_delay <= 0.05
        named = [j for j, e in enumerate(info["engaged_joints"]) if e]
        assert named == [joint], (joint, named)


def test_demo_runs_end_to_end(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    demo = Path(__file__).resolve().parent.parent / "examples" / "demo.py"
    out = subprocess.run(
        [sys.executable, str(demo), "--out", str(tmp_path), "--episodes", "20"], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "NoFTC / AnalyticFTC" in out.stdout and "analytic-adaptive" in out.stdout
    assert (tmp_path / "paper_figure.png").stat().st_size > 10_000
    assert "analytic-adaptive" in (tmp_path / "demo_results.md").read_text()


class _Constant:
    """A policy that outputs one fixed correction."""

    def __init__(self, value):
        self.value = np.asarray(value, dtype=np.float32)

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(obs)
        return np.broadcast_to(self.value, (*obs.shape[:-1], 3)).copy(), state


def test_controller_prior_is_eq17_plus_a_gated_small_residual():
    """``AnalyticPlus``: a zero residual is the analytic FTC's correction bit for bit; a
    residual acts only while the adaptive laws run, scaled by RESIDUAL_SCALE (clipped
    to [-1, 1] first), the sum clipped to [-1, 1]; the prior reads the env's action scale."""
    from scara_fault import AnalyticPlus
    from scara_fault.layout import obs_slice
    from scara_fault.policies import RESIDUAL_SCALE, with_prior

    env = make(role="controller", action_scale=(10.0, 20.0, 5.0))
    options = {"faults": [{"kind": "viscous", "joint": 1, "magnitude": 4.0, "onset": 0.3}]}
    obs, _ = env.reset(seed=0, options=options)
    base, zero, plus = (
        AnalyticFTC(env),
        AnalyticPlus(_Constant([0, 0, 0]), env),
        AnalyticPlus(_Constant([3, -0.5, 0.5]), env),
    )
    adapting_seen = idle_seen = False
    for _ in range(60):
        want, _ = base.predict(obs)
        np.testing.assert_array_equal(zero.predict(obs)[0], want)
        got, _ = plus.predict(obs)
        if obs[obs_slice("controller", "adapting")] > 0.5:
            adapting_seen = True
            expect = np.clip(want + RESIDUAL_SCALE * np.array([1.0, -0.5, 0.5]), -1, 1).astype(np.float32)
            np.testing.assert_array_equal(got, expect)
        else:
            idle_seen = True
            np.testing.assert_array_equal(got, want)
        obs, *_ = env.step(got)
    assert adapting_seen and idle_seen
    # The action scale comes from the env: eq. 17's correction normalised by it.
    assert np.array_equal(plus.prior.action_scale, [10.0, 20.0, 5.0])
    batch = np.stack([obs, obs])
    np.testing.assert_array_equal(plus.predict(batch)[0], np.stack([plus.predict(obs)[0]] * 2))
    with pytest.raises(ValueError, match=r"prior = 'analytic' in role 'isolator'.*'supervisor', 'controller'"):
        with_prior(_Constant([0, 0, 0]), "analytic", "isolator")
