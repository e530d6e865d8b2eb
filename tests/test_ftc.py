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
        info = env.unwrapped._info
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
