"""The calibrated classical baseline (scara_fault.calibration, ``analytic-calibrated``)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from scara_fault import AnalyticFTC
from scara_fault.benchmark import evaluate, paired_differences, summarize
from scara_fault.calibration import (
    Calibration,
    calibrate,
    find_calibration,
    load_calibration,
    packaged_calibrations,
    peak_traces,
)
from scara_fault.registry import load_policy
from scara_fault.rollout import episode_outcome, episode_score
from scara_fault.suites import get_suite


def _cut(suite_id: str, n_healthy: int, n_faulty: int, split: str = "test"):
    s = get_suite(suite_id, split=split)
    h = [e for e in s.episodes if e.healthy][:n_healthy]
    f = [e for e in s.episodes if not e.healthy][:n_faulty]
    return dataclasses.replace(s, episodes=tuple(h + f))


@pytest.mark.parametrize("suite", ["paper-v2", "standard-v2", "hard-v2"])
def test_the_shipped_calibrations_are_what_the_command_fits_on_validation(suite):
    shipped = load_calibration(packaged_calibrations()[suite])
    fresh = calibrate(suite)
    assert fresh == shipped
    assert shipped.env_kwargs == get_suite(suite).env_kwargs
    assert shipped.healthy_episodes == sum(e.healthy for e in get_suite(suite, split="validation").episodes)


def test_calibration_reads_the_validation_split_only():
    val = get_suite("paper-v2", split="validation")
    traces = peak_traces(val)
    assert calibrate("paper-v2", traces=traces) == calibrate("paper-v2")
    test_traces = peak_traces(get_suite("paper-v2"))
    assert any(not np.array_equal(a[1], b[1]) for a, b in zip(traces, test_traces, strict=True))


def _fake_suite(n_healthy: int):
    s = get_suite("paper-v2", split="validation")
    healthy = [e for e in s.episodes if e.healthy][:1]
    faulty = [e for e in s.episodes if not e.healthy][:1]
    eps = tuple(healthy * n_healthy + faulty)
    return dataclasses.replace(s, episodes=eps), faulty[0]


def test_the_level_is_the_conformal_order_statistic_and_the_promise_follows():
    n = 99
    suite, faulty = _fake_suite(n)
    t = np.arange(1, 501) * 0.01
    onset = faulty.faults[0]["onset"]
    pre = np.full((500, 3, 3), 0.01)
    pre[t <= onset] = 0.2  # the shape: 0.2 on every channel before the onset
    pre[t > onset] = 5.0  # after the onset (ignored)
    traces = []
    for i in range(n):  # healthy maxima 0.2 * (1 + i / 100): statistics 1.00 .. 1.98
        p = np.full((500, 3, 3), 0.01)
        p[250, i % 3, (i // 3) % 3] = 0.2 * (1 + i / 100)
        traces.append((t, p))
    traces.append((t, pre))
    for target, k in ((0.0, 99), (0.05, 95), (0.5, 50)):
        cal = calibrate(suite, target=target, margin=1.0, traces=traces)
        assert k == min(n, math.ceil((n + 1) * (1 - target)))
        assert np.allclose(cal.array, 0.2 * (1 + (k - 1) / 100))
        assert cal.promised_rate == pytest.approx(1 - k / (n + 1))
    cal = calibrate(suite, margin=1.5, traces=traces)
    assert np.allclose(cal.array, 1.5 * 0.2 * 1.98)


def test_calibrated_engagement_is_the_first_exceedance_of_the_noftc_traces():
    """Until a supervisor engages, its episode is the never-engaging one: the
    benchmark's outcome, delay and score follow from the traces exactly."""
    suite = _cut("standard-v2", 12, 36)
    cal = load_calibration(packaged_calibrations()["standard-v2"])
    eps = evaluate("analytic-calibrated", suite)
    for m, ep, (tt, pp) in zip(eps, suite.episodes, peak_traces(suite), strict=True):
        assert m.seed == ep.seed
        hit = np.flatnonzero(np.any(pp > cal.array, axis=(1, 2)))
        eng = float(tt[hit[0]]) if hit.size else float("inf")
        assert m.engage_time == eng or (np.isnan(m.engage_time) and eng == float("inf"))
        act = m.activation if np.isfinite(m.activation) else float("inf")  # the kernel's truth (score v3)
        outcome = episode_outcome(m.healthy, eng, act)
        assert m.outcome == outcome
        assert m.score == pytest.approx(episode_score(m.healthy, outcome, eng - act), abs=1e-9)


def test_unit_constants_are_the_guaranteed_thresholds():
    suite = _cut("standard-v2", 4, 20)
    ones = Calibration("x", {}, ((1.0,) * 3,) * 3, 0.0, 1.0, 0.0, 1, 1)
    pol = AnalyticFTC(None, role="supervisor", threshold="calibrated", calibration=ones)
    a = evaluate(pol, suite, name="ones")
    b = evaluate("analytic-adaptive", suite)
    assert [x.outcome for x in a] == [y.outcome for y in b]
    np.testing.assert_array_equal([x.engage_time for x in a], [y.engage_time for y in b])  # NaN: never


def test_calibrated_beats_the_guaranteed_thresholds_on_a_cut_of_standard():
    suite = _cut("standard-v2", 48, 96)
    eps = evaluate("analytic-calibrated", suite) + evaluate("analytic-adaptive", suite)
    (row,) = paired_differences(eps)
    assert row[1] == "analytic-calibrated" and row[2] > 3.0 and row[3] > 0.0
    assert summarize([e for e in eps if e.policy == "analytic-calibrated"]).metrics["false_alarm_rate"][0] == 0.0


def test_a_calibration_is_selected_by_the_env_configuration():
    assert find_calibration({"preset": "randomized"}).suite == "standard-v3"  # the newest
    assert find_calibration({"preset": "randomized"}, "standard-v2").suite == "standard-v2"  # its own
    assert find_calibration(get_suite("hard-v1").env_kwargs).suite == "hard-v3"
    with pytest.raises(ValueError, match="no packaged calibration for the env configuration"):
        find_calibration({"preset": "randomized", "kp": 10.0})
    with pytest.raises(ValueError, match="needs a calibration file"):
        load_policy("analytic-calibrated", "supervisor")


def test_a_calibration_file_is_checked(tmp_path):
    good = json.loads(packaged_calibrations()["paper-v2"].read_text())
    f = tmp_path / "c.json"
    f.write_text(json.dumps(good))
    name, pol = load_policy(f"analytic-calibrated:{f}", "supervisor")
    assert name == "analytic-calibrated (c)" and np.array_equal(pol.scales, np.array(good["constants"]))
    for bad in ({**good, "format": 0}, {**good, "constants": [[1, 2, 3]]}, {**good, "constants": [[-1] * 3] * 3}):
        f.write_text(json.dumps(bad))
        with pytest.raises(ValueError, match="c.json"):
            load_calibration(f)
    f.write_text("{")
    with pytest.raises(ValueError, match="cannot read calibration file"):
        load_calibration(f)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_policy(f"analytic-calibrated:{tmp_path / 'nope.json'}", "supervisor")


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"target": 1.0}, "target"),
        ({"target": -0.1}, "target"),
        ({"margin": 0.5}, "margin"),
        ({"margin": float("nan")}, "margin"),
    ],
)
def test_calibrate_refuses_out_of_range_settings(kw, match):
    with pytest.raises(ValueError, match=match):
        calibrate("paper-v2", **kw)


def test_policy_refuses_a_malformed_calibration():
    with pytest.raises(ValueError, match="calibration"):
        AnalyticFTC(None, role="supervisor", threshold="calibrated")
    with pytest.raises(ValueError, match="calibration"):
        AnalyticFTC(None, role="supervisor", threshold="calibrated", calibration=np.ones(3))
    with pytest.raises(ValueError, match="calibration"):
        AnalyticFTC(None, role="supervisor", threshold="adaptive", calibration=np.ones((3, 3)))


def test_a_calibration_run_outside_its_env_says_so(tmp_path):
    f = tmp_path / "std.json"
    f.write_text(packaged_calibrations()["standard-v3"].read_text())
    with pytest.warns(UserWarning, match="holds only where it was fitted"):
        load_policy(f"analytic-calibrated:{f}", "supervisor", env_kwargs=get_suite("mismatch").env_kwargs)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_policy(f"analytic-calibrated:{f}", "supervisor", env_kwargs=get_suite("standard").env_kwargs)


def test_the_calibrate_command_writes_what_calibrate_fits(tmp_path, capsys):
    from scara_fault.cli import main

    out = tmp_path / "paper.json"
    assert main(["calibrate", "--suite", "paper-v2", "--out", str(out)]) == 0
    assert load_calibration(out) == load_calibration(packaged_calibrations()["paper-v2"])
    out2 = tmp_path / "kp.json"
    assert main(["calibrate", "--suite", "paper-v2", "--set", "kp=150", "--out", str(out2)]) == 0
    assert load_calibration(out2).env_kwargs == {"preset": "paper", "kp": 150}
    assert main(["calibrate", "--suite", "paper-v2", "--set", "kp"]) == 2
    assert "expected KEY=VALUE" in capsys.readouterr().err


def test_a_study_needs_the_calibration_file_and_records_its_content(tmp_path):
    from scara_fault.study import SpecError, code_in_spec, parse_spec, policy_digest

    small = (files_root() / "studies" / "small.toml").read_text()
    with pytest.raises(SpecError, match="needs its calibration file"):
        parse_spec(small.replace('"noftc"]', '"analytic-calibrated"]'))
    f = tmp_path / "cal.json"
    f.write_text(packaged_calibrations()["standard-v3"].read_text())
    spec = parse_spec(small.replace('"noftc"]', f'"analytic-calibrated:{f}"]'))
    assert code_in_spec(spec) == []  # a calibration file is data, not code
    before = policy_digest(f"analytic-calibrated:{f}")
    raw = json.loads(f.read_text())
    raw["margin"] = 1.2
    f.write_text(json.dumps(raw))
    assert policy_digest(f"analytic-calibrated:{f}") != before  # a resume with another calibration is refused


def files_root():
    from importlib.resources import files

    return files("scara_fault")
