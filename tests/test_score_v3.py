"""Score v3: delays from activation (the first time a fault acts), faults that never
act leave an episode healthy, per-fault detection, the isolation-aware score and the
score's sensitivity to its free choices."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import scara_fault  # noqa: F401
from scara_fault.benchmark import evaluate, sensitivity, sensitivity_table, summarize
from scara_fault.suites import Episode, get_suite


def _run(faults, seed=11, steps=500, **kw):
    env = gym.make("ScaraFault-v0", ground_truth=True, **kw)
    env.reset(seed=seed, options={"faults": faults})
    infos = []
    for _ in range(steps):
        _, _, term, trunc, info = env.step(0)
        infos.append(info)
        if term or trunc:
            break
    return infos


def test_an_abrupt_fault_acts_at_its_onset_and_a_sensor_fault_at_the_first_reading():
    for fault in (
        {"kind": "viscous", "joint": 0, "magnitude": 4.0, "onset": 1.0},
        {"kind": "actuator_bias", "joint": 2, "magnitude": 2.0, "onset": 1.0},
        {"kind": "sensor_bias", "joint": 1, "magnitude": 0.01, "onset": 1.0},
    ):
        info = _run([fault], steps=150)[-1]
        act = info["fault_activation"][0]
        assert 1.0 <= act <= 1.0 + 1e-3 + 1e-12, (fault["kind"], act)
        assert np.all(np.isinf(info["fault_activation"][1:]))


def test_a_fault_that_never_acts_keeps_its_activation_at_inf():
    """A saturation at the full actuator limit never clips the (already limited) command."""
    fault = {"kind": "actuator_saturation", "joint": 0, "magnitude": 1.0, "onset": 0.5}
    infos = _run([fault], preset="paper")
    assert all(np.isinf(i["fault_activation"][0]) for i in infos)
    assert infos[-1]["fault_active"]  # begun (nominal onset), but never acting


def test_a_region_fault_acts_only_when_its_region_is_entered():
    fault = {
        "kind": "coulomb",
        "joint": 0,
        "magnitude": 2.0,
        "onset": 0.5,
        "profile": "region",
        "region_var": "speed",
        "region": (50.0, 100.0),
    }
    infos = _run([fault], preset="paper")
    assert np.isinf(infos[-1]["fault_activation"][0])  # the arm never moves at 50 rad/s
    fault["region"] = (0.0, 100.0)
    act = _run([fault], preset="paper")[-1]["fault_activation"][0]
    assert 0.5 <= act <= 0.501


def _cut(suite_id: str, every: int):
    s = get_suite(suite_id)
    return dataclasses.replace(s, episodes=s.episodes[::every])


def test_inert_faulty_episodes_are_scored_as_healthy():
    s = get_suite("standard-v2")
    inert = Episode(
        s.episodes[0].seed,
        ({"kind": "actuator_saturation", "joint": 1, "magnitude": 1.0, "onset": 1.0, "profile": "abrupt"},),
    )
    acting = Episode(
        s.episodes[0].seed,
        ({"kind": "actuator_bias", "joint": 1, "magnitude": 3.0, "onset": 1.0, "profile": "abrupt"},),
    )
    suite = dataclasses.replace(s, episodes=(inert, acting))
    never, always = evaluate("noftc", suite), evaluate("analytic-adaptive", suite)
    assert never[0].healthy and never[0].inert and never[0].outcome == "correct" and never[0].score == 100.0
    assert np.isnan(never[0].activation) and never[0].faults_acted == 0
    assert not never[1].healthy and not never[1].inert and never[1].outcome == "missed"
    assert never[0].score_v2 == 0.0  # v2 counted it as a missed fault
    det = always[1]
    assert det.outcome == "detected" and det.delay == pytest.approx(det.engage_time - det.activation)
    assert det.faults_acted == det.faults_detected == 1


def test_delays_count_from_activation_not_from_the_nominal_onset():
    eps = evaluate("analytic-adaptive", _cut("standard-v2", 3))
    det = [e for e in eps if e.outcome == "detected"]
    assert det and all(e.activation >= e.onset and e.delay == e.engage_time - e.activation for e in det)
    assert any(e.activation > e.onset + 0.05 for e in det)  # intermittent and region profiles
    assert not any(e.outcome == "premature" for e in eps)  # the guaranteed alarm never precedes a fault's action


def test_per_fault_detection_and_the_isolation_aware_score():
    s = _cut("hard-v2", 2)
    for role in ("supervisor", "isolator"):
        eps = evaluate("analytic-adaptive", s, role=role)
        m = summarize(eps).metrics
        faulty = [e for e in eps if not e.healthy]
        acted = sum(e.faults_acted for e in faulty)
        assert acted > len(faulty)  # several faults per episode in hard
        assert m["per_fault_detection"][0] == pytest.approx(sum(e.faults_detected for e in faulty) / acted)
        for e in eps:
            assert e.iso_score <= e.score
            if not e.healthy and e.iso_score != e.score:
                assert (e.isolation if role == "isolator" else e.bank_joint) != "correct"
        assert m["iso_score"][0] <= m["score"][0]


def test_the_sensitivity_table_recomputes_the_default_composite():
    s = _cut("standard-v2", 4)
    eps = evaluate("analytic-adaptive", s) + evaluate("noftc", s)
    rows = sensitivity(eps)
    assert len(rows) == 9
    default = next(r for r in rows if r[1] == 0.25 and r[2] == 0.5)[3]
    for pol in ("analytic-adaptive", "noftc"):
        assert default[pol] == pytest.approx(summarize([e for e in eps if e.policy == pol]).metrics["score"][0])
    assert next(r for r in rows if r[1] == 0.25 and r[2] == 0.7)[3]["noftc"] == pytest.approx(70.0)
    assert "same ranking as default" in sensitivity_table(eps)


def test_the_score_reward_before_activation_does_not_tell_faulty_from_healthy():
    """v2 paid healthy episodes from the first step and faulty ones nothing before the
    onset, so the reward told the agent which one it was in; v3 pays the same until a
    fault acts, and the return is still the episode score."""
    fault = {"kind": "viscous", "joint": 0, "magnitude": 4.0, "onset": 3.0}
    runs = []
    for faults in ([], [fault]):
        env = gym.make("ScaraFault-v0", reward_mode="score", ground_truth=True)
        env.reset(seed=5, options={"faults": faults})
        rewards, times = [], []
        for _ in range(500):
            _, r, term, trunc, info = env.step(0)
            rewards.append(r)
            times.append(info["time"])
            if term or trunc:
                break
        runs.append((np.array(times), np.array(rewards)))
    (t, healthy), (_, faulty) = runs
    before = t < 3.0
    assert np.array_equal(healthy[before], faulty[before]) and healthy[before].sum() > 50.0
    assert healthy.sum() == pytest.approx(100.0) and faulty.sum() == pytest.approx(0.0, abs=1e-9)
