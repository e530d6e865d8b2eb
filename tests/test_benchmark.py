"""The benchmark harness: suites, metrics, determinism, errors, atomic output, CLI."""

import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest

from scara_fault._core import FAULT_KINDS
from scara_fault.benchmark import (
    evaluate,
    markdown_table,
    run_benchmark,
    summarize,
    tradeoff_curve,
    tradeoff_from_traces,
)
from scara_fault.cli import main
from scara_fault.suites import (
    _GUARANTEED,
    _REL_BANDS,
    EVAL_SEED_BASE,
    SUITE_IDS,
    SUITES,
    VALIDATION_SEED_BASE,
    VERSIONS,
    get_suite,
)


def test_suites_are_versioned_seeded_and_disjoint_from_training_seeds():
    for name in (*SUITES, *SUITE_IDS):
        a, b = get_suite(name), get_suite(name)
        newest = f"{name}-v{VERSIONS[name][-1]}" if "-v" not in name else name
        assert a.id == newest and a.episodes == b.episodes
        seeds = [e.seed for e in a.episodes]
        assert min(seeds) >= EVAL_SEED_BASE and len(set(seeds)) == len(seeds)
        assert any(e.healthy for e in a.episodes) and any(not e.healthy for e in a.episodes)
    std = get_suite("standard")
    kinds = {e.faults[0]["kind"] for e in std.episodes if e.faults}
    profiles = {e.faults[0]["profile"] for e in std.episodes if e.faults}
    assert len(kinds) == 12 and profiles == {"abrupt", "incipient", "intermittent", "region"}
    assert any(len(e.faults) > 1 for e in get_suite("hard").episodes)
    with pytest.raises(ValueError, match="unknown suite"):
        get_suite("impossible")
    with pytest.raises(ValueError, match="unknown suite"):
        get_suite("standard-v4")
    with pytest.raises(ValueError, match="unknown suite"):
        get_suite("mismatch-v2")
    # v2 adds healthy episodes (a false-alarm rate of 0.01 becomes resolvable) and keeps
    # every faulty episode of v1; the kinds are pinned, not read from the kernel.
    for name in ("paper", "standard", "hard"):
        v1, v2 = get_suite(f"{name}-v1"), get_suite(f"{name}-v2")
        assert sum(e.healthy for e in v2.episodes) > sum(e.healthy for e in v1.episodes)
        assert [e for e in v1.episodes if not e.healthy] == [e for e in v2.episodes if not e.healthy]
    assert kinds <= set(FAULT_KINDS)
    # v3 (and mismatch-v1): >= 1000 healthy episodes, bands relative to the guaranteed size.
    for name in SUITES:
        s = get_suite(name)
        assert s.version == VERSIONS[name][-1] and sum(e.healthy for e in s.episodes) >= 1000
        if name != "paper":
            bands = {e.band for e in s.episodes if e.faults}
            assert {"below", "near", "above", "low", "high"} <= bands
            for e in s.episodes:
                if e.band in ("below", "near", "above"):
                    f = e.faults[0]
                    ratio = abs(f["magnitude"]) / _GUARANTEED[f["kind"]][f["joint"]]
                    lo, hi = _REL_BANDS[e.band]
                    assert lo <= ratio <= hi or (f["kind"] == "actuator_gain" and abs(f["magnitude"]) == 0.9)
    assert get_suite("mismatch").env_kwargs["plant_excess"] > 1.0


def test_validation_split_shares_the_structure_not_the_episodes():
    """Selection on the validation split never sees a test or a training episode."""
    for name in SUITE_IDS:
        test, val = get_suite(name), get_suite(name, split="validation")
        assert val.id == f"{test.id}-validation" and val.env_kwargs == test.env_kwargs
        assert len(val.episodes) == len(test.episodes)
        assert [e.healthy for e in val.episodes] == [e.healthy for e in test.episodes]
        if not name.startswith("hard"):  # hard draws how many faults its multi-fault episodes have
            assert [e.label for e in val.episodes] == [e.label for e in test.episodes]
        seeds = {e.seed for e in val.episodes}
        assert min(seeds) >= VALIDATION_SEED_BASE and not seeds & {e.seed for e in test.episodes}
        onsets = lambda s: [f["onset"] for e in s.episodes for f in e.faults]  # noqa: E731
        assert onsets(val) != onsets(test)  # its own draws
    with pytest.raises(ValueError, match=r"split = 'train': expected one of \['test', 'validation'\]"):
        get_suite("standard", split="train")


def test_baselines_on_standard_are_deterministic_fast_and_ordered():
    t0 = time.perf_counter()
    first, _ = run_benchmark(suites=("standard",), plots=False)
    elapsed = time.perf_counter() - t0
    second, _ = run_benchmark(suites=("standard",), plots=False)
    assert markdown_table(first) == markdown_table(second)
    assert elapsed < 120.0, elapsed
    score = {s.policy: s.metrics["score"][0] for s in first}
    assert score["analytic-adaptive"] > score["noftc"] > score["random"]
    adaptive = {s.policy: s for s in first}["analytic-adaptive"].metrics
    assert adaptive["detection_rate"][1] <= adaptive["detection_rate"][0] <= adaptive["detection_rate"][2]
    assert adaptive["false_alarm_rate"][0] < 0.05


def test_episode_metrics_follow_first_alarm_semantics():
    eps = evaluate("analytic-adaptive", "paper-v2")
    assert len(eps) == len(get_suite("paper-v2").episodes)
    for e in eps:
        if e.healthy:
            assert e.outcome == "correct" and e.score == 100.0
        else:
            assert e.outcome == "detected" and 0.0 <= e.delay <= 0.05 and e.score > 80.0
    never = evaluate("noftc", "paper-v2")
    assert {e.outcome for e in never if not e.healthy} == {"missed"}
    assert summarize(never).metrics["score"][0] == pytest.approx(50.0)


def test_isolator_role_reports_isolation_accuracy():
    s = summarize(evaluate("analytic-adaptive", "paper", role="isolator"))
    acc = s.metrics["isolation_accuracy"][0]
    assert 0.9 <= acc <= 1.0, acc
    m = s.metrics
    assert m["bank_joint_correct"][0] >= 0.9 and m["bank_joint_wrong"][0] == 0.0
    assert m["bank_class_wrong"][0] <= 0.05
    for what in ("correct", "wrong", "undecided"):  # the three add up
        assert 0.0 <= m[f"isolation_{what}"][0] <= 1.0
    assert sum(m[f"bank_class_{w}"][0] for w in ("correct", "wrong", "undecided")) == pytest.approx(1.0)


def test_bad_policies_and_suites_get_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        evaluate(str(tmp_path / "missing.zip"), "paper")
    with pytest.raises(ValueError, match="unknown policy"):
        evaluate("telepathy", "paper")
    with pytest.raises(ValueError, match="unknown suite"):
        evaluate("noftc", "nope")
    with pytest.raises(ValueError, match="shape"):
        evaluate(lambda obs: np.zeros((obs.shape[0], 2), dtype=np.int64), "paper")
    with pytest.raises(ValueError, match="0/1"):
        evaluate(lambda obs: np.full(obs.shape[0], 0.5), "paper")
    with pytest.raises(ValueError, match="outside"):
        evaluate(lambda obs: np.full(obs.shape[0], 3), "paper")


def test_interrupted_benchmark_leaves_no_results(tmp_path):
    calls = [0]

    def flaky(obs):
        calls[0] += 1
        if calls[0] > 50:
            raise KeyboardInterrupt
        return np.zeros(obs.shape[0], dtype=np.int64)

    with pytest.raises(KeyboardInterrupt):
        run_benchmark(["noftc", flaky], suites=("paper",), out=tmp_path, plots=False)
    assert list(tmp_path.iterdir()) == []


def test_benchmark_writes_csv_markdown_and_plots(tmp_path):
    run_benchmark(["analytic-adaptive", "noftc"], suites=("paper",), out=tmp_path, tradeoff_thresholds=(0.01, 0.05))
    names = {p.name for p in tmp_path.iterdir()}
    assert {"episodes.csv", "summary.csv", "summary.md", "scores.png", "delays.png", "tradeoff.png"} <= names
    assert not any(n.startswith(".partial") for n in names)
    assert "analytic-adaptive" in (tmp_path / "summary.md").read_text()


def test_the_tradeoff_figure_has_a_curve_per_suite(tmp_path, monkeypatch):
    """Every suite gets its fixed-threshold curve (from that suite's own noftc run, traced),
    keyed like the summaries, with the detection rate beside the false alarms and delay."""
    import scara_fault.plots as plots

    got: dict = {}
    real = plots.benchmark_plots

    def spy(out, summaries, episodes, curves):
        got.update(curves)
        return real(out, summaries, episodes, curves)

    monkeypatch.setattr(plots, "benchmark_plots", spy)
    summaries, _ = run_benchmark(
        ["analytic-adaptive"], suites=("paper", "paper-v2"), out=tmp_path, tradeoff_thresholds=(0.01, 0.05, 0.2)
    )
    assert sorted(got) == sorted({s.suite for s in summaries}) == ["paper-v2", "paper-v3"]
    for suite, curve in got.items():
        c = np.array(curve)
        assert c.shape == (3, 4) and np.all((0 <= c[:, 3]) & (c[:, 3] <= 1)), suite
        traces: list = []
        eps = evaluate("noftc", suite, peak_trace=traces)
        np.testing.assert_array_equal(c, np.array(tradeoff_from_traces(eps, traces, (0.01, 0.05, 0.2))))
    assert (tmp_path / "tradeoff.png").stat().st_size > 10_000


def test_tradeoff_from_one_noftc_run_is_the_curve_of_one_run_per_threshold():
    # Until it engages, a fixed-threshold supervisor's episode is the never-engaging one
    # bit for bit, so one traced run of noftc gives every threshold's outcome.
    thresholds = (0.01, 0.03, 0.05, 0.1, 0.2, 0.5)
    traces: list = []
    eps = evaluate("noftc", "paper", peak_trace=traces)
    assert len(traces) == len(eps)
    fast = np.array(tradeoff_from_traces(eps, traces, thresholds))
    slow = np.array(tradeoff_curve("paper", thresholds))
    np.testing.assert_array_equal(fast, slow)  # NaN (no detection) equal to NaN
    assert np.isfinite(fast[:, 1]).all() and np.isfinite(fast[:, 2]).any()
    with pytest.raises(ValueError, match="peak_trace needs the supervisor role"):
        evaluate("noftc", "paper", role="isolator", peak_trace=[])


def test_cli(tmp_path):
    code = main(["benchmark", "--suite", "paper", "--policy", "noftc", "--out", str(tmp_path), "--no-plots", "--quiet"])
    assert code == 0 and (tmp_path / "summary.csv").is_file()
    assert main(["benchmark", "--suite", "paper", "--policy", str(tmp_path / "nope.zip"), "--quiet"]) == 2
    out = subprocess.run(
        [sys.executable, "-m", "scara_fault.cli", "benchmark", "--suite", "bogus"], capture_output=True
    )
    assert out.returncode == 2 and b"invalid choice" in out.stderr


def test_tables_are_written_before_the_plots(tmp_path, monkeypatch):
    import scara_fault.plots

    def broken(*args, **kwargs):
        raise RuntimeError("a plot failed")

    monkeypatch.setattr(scara_fault.plots, "benchmark_plots", broken)
    with pytest.raises(RuntimeError, match="a plot failed"):
        run_benchmark(["noftc"], ["paper"], out=tmp_path, tradeoff_thresholds=None)
    for name in ("summary.md", "summary.csv", "episodes.csv"):
        assert (tmp_path / name).is_file(), name


def test_an_episode_that_ends_early_is_scored_from_its_own_end():
    """A sub-env that diverges is autoreset on the next step; its row must still describe
    the episode that diverged (engagement, divergence), not the next one."""
    from scara_fault.policies import AnalyticFTC
    from scara_fault.rollout import rollout_batch
    from scara_fault.vector import ScaraFaultVectorEnv

    env = ScaraFaultVectorEnv(num_envs=2, preset="paper", ground_truth=True, max_episode_steps=300)
    fault = [{"kind": "viscous", "joint": 0, "magnitude": 4.0, "onset": 0.5}]
    # Sub-env 0 diverges at once (a joint-speed limit below the reference's speed).
    configs = [{"preset": "paper", "max_speed": 1e-3}, {"preset": "paper"}]
    rows = rollout_batch(env, AnalyticFTC(env), "analytic", [1, 2], [fault, fault], 300, configs=configs)
    assert rows[0]["diverged"] and not rows[1]["diverged"]
    # Sub-env 0 ended before its fault acted: a healthy (inert) episode in score v3.
    assert rows[0]["inert"] and rows[0]["outcome"] == "correct" and rows[1]["outcome"] == "detected"
    env.close()


@pytest.mark.parametrize(
    ("role", "policy"),
    [("supervisor", "analytic-adaptive"), ("supervisor", "random"), ("isolator", "analytic-adaptive")],
)
def test_score_reward_mode_returns_the_episode_score(role, policy):
    """With reward_mode="score" an episode's return is its benchmark score, episode by
    episode (detected, premature, missed, false alarm, correct healthy alike)."""
    import dataclasses

    from scara_fault.suites import get_suite

    s = get_suite("standard-v2")
    s = dataclasses.replace(s, episodes=s.episodes[::4], env_kwargs={**s.env_kwargs, "reward_mode": "score"})
    metrics = evaluate(policy, s, role=role, num_envs=64)
    assert len({m.outcome for m in metrics}) >= 2
    for m in metrics:
        if not m.diverged:
            assert m.episode_return == pytest.approx(m.score, abs=1e-6), (m.outcome, m.episode_return, m.score)


class _NamesQ1:
    """An isolator that names q1 once any peak ratio crossed 1 (and keeps it): the
    analytic detection with the wrong joint for every fault not on q1."""

    role = "isolator"

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        from scara_fault.layout import obs_slice

        hit = (obs[:, obs_slice("isolator", "peak_ratio")] > 1.0).any(axis=1)
        held = obs[:, obs_slice("isolator", "engaged_joints")][:, 0] > 0.5
        out = np.zeros((len(obs), 3), dtype=np.int8)
        out[:, 0] = hit | held
        return out, state


@pytest.mark.parametrize("policy", ["analytic-adaptive", _NamesQ1()])
def test_isolation_score_reward_mode_returns_the_isolation_aware_score(policy):
    """reward_mode="isolation_score": an isolator's return is its iso_score, episode by
    episode: its score with exactly the faulty joints named at the end, 0 otherwise."""
    import dataclasses

    from scara_fault.suites import get_suite

    s = get_suite("standard-v3")
    s = dataclasses.replace(s, episodes=s.episodes[::4], env_kwargs={**s.env_kwargs, "reward_mode": "isolation_score"})
    metrics = evaluate(policy, s, role="isolator", num_envs=64, name="p")
    # Detections named right (return = score) and not (return 0 < score) both occur.
    assert any(m.score > 0 and m.iso_score == m.score and not m.healthy for m in metrics)
    assert any(m.score > 0 and m.iso_score == 0 for m in metrics)
    for m in metrics:
        if not m.diverged:
            assert m.episode_return == pytest.approx(m.iso_score, abs=1e-6), (m.isolation, m.episode_return)
    with pytest.raises(ValueError, match='reward_mode = "isolation_score".*supervisor'):
        gym.make("ScaraFault-v0", reward_mode="isolation_score")


def _same(a, b):
    return a == b or (isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b))


def _episodes(role):
    """Episodes that exercise the rollouts: healthy, a fault of each class, one that
    diverges at once, a mismatched plant."""
    from scara_fault._core import FAULT_KIND_TABLE

    kinds = ["viscous", "coulomb", "actuator_gain", "actuator_bias", "sensor_bias"]
    mid = {k: sum(FAULT_KIND_TABLE[k]["sample"]) / 2 for k in kinds}
    faults = [[]] + [
        [{"kind": k, "joint": i % 3, "magnitude": mid[k], "onset": 0.3 + 0.1 * i}] for i, k in enumerate(kinds)
    ]
    faults += [faults[1], []]
    configs = [{"preset": "paper", "role": role} for _ in faults]
    configs[6] = {**configs[6], "max_speed": 1e-3}  # diverges at once
    configs[7] = {**configs[7], "mass_mismatch": 0.1}
    return faults, configs, list(range(31, 31 + len(faults)))


def _rollout_env(role, num_envs, threads):
    from scara_fault.vector import ScaraFaultVectorEnv

    return ScaraFaultVectorEnv(
        num_envs=num_envs,
        preset="paper",
        ground_truth=True,
        max_episode_steps=150,
        autoreset_mode="disabled",
        num_threads=threads,
        role=role,
    )


def _assert_same_rows(rows, want, what=""):
    assert len(rows) == len(want), what
    for i, (r, w) in enumerate(zip(rows, want, strict=True)):
        bad = {k: (r[k], w[k]) for k in w if not _same(r[k], w[k])}
        assert not bad and r.keys() == w.keys(), f"{what} episode {i}: {bad}"


def _assert_same_traces(traces, want):
    assert len(traces) == len(want)
    for (t, p), (tw, pw) in zip(traces, want, strict=True):
        np.testing.assert_array_equal(t, tw)
        np.testing.assert_array_equal(p, pw)


@pytest.mark.parametrize("role", ["supervisor", "isolator"])
@pytest.mark.parametrize("which", ["adaptive", "fixed", "noftc"])
def test_native_rollouts_are_the_python_step_loop_bit_for_bit(which, role):
    """The kernel's copies of the baselines (``native_rule``) give every number the
    Python loop gives: outcomes, delays, RMSE, returns, the truth at each end, traces."""
    from scara_fault.policies import AnalyticFTC, NoFTC
    from scara_fault.rollout import _native_rule, rollout_batch

    faults, configs, seeds = _episodes(role)
    for num_envs, threads in [(len(faults), 2), (len(faults) + 3, 1)]:  # padded: the tail group is short
        env = _rollout_env(role, num_envs, threads)
        pol = {"adaptive": AnalyticFTC(env), "fixed": AnalyticFTC(env, threshold="fixed"), "noftc": NoFTC(env)}[which]
        assert _native_rule(pol, env) is not None, "the kernel runs this policy here"
        runs = []
        for native in (True, False):
            traces: list | None = [] if role == "supervisor" else None
            rows = rollout_batch(
                env,
                pol,
                which,
                seeds,
                faults,
                150,
                configs=configs,
                record_plant=True,
                peak_trace=traces,
                native=native,
            )
            runs.append((rows, traces))
        (rows, traces), (want, want_traces) = runs
        _assert_same_rows(rows, want)
        if traces is not None:
            _assert_same_traces(traces, want_traces)
        env.close()
    assert rows[6]["diverged"] and (traces is None or len(traces[6][0]) == 1)
    if which != "noftc":
        assert {r["outcome"] for r in rows} >= {"detected", "correct"}, [r["outcome"] for r in rows]
    if role == "isolator" and which == "adaptive":
        assert {r["isolation"] for r in rows} >= {"correct"}, [r["isolation"] for r in rows]


@pytest.mark.parametrize("role", ["supervisor", "isolator"])
def test_policies_rolled_out_together_are_each_policys_own_rollout(role):
    """rollout_policies shares an episode between the kernel's baselines until their
    actions differ, and runs the others (here the random policy) in the step loop:
    each policy's rows are those of its own Python-loop rollout, in order."""
    from scara_fault.policies import AnalyticFTC, NoFTC, RandomPolicy
    from scara_fault.rollout import rollout_batch, rollout_policies

    faults, configs, seeds = _episodes(role)
    env = _rollout_env(role, len(faults), 2)
    pols = [
        ("adaptive", AnalyticFTC(env)),
        ("random", RandomPolicy(env, engage_prob=0.05)),
        ("noftc", NoFTC(env)),
        ("fixed", AnalyticFTC(env, threshold="fixed")),
        # The kernel's copy of the calibrated rule (constants that bite on these episodes).
        (
            "calibrated",
            AnalyticFTC(env, threshold="calibrated", calibration=[[0.5, 0.6, 0.7], [0.45, 0.55, 0.65], [0.8] * 3]),
        ),
    ]
    assert pols[-1][1].native_rule()[0] == "analytic_calibrated"
    traces = [[] for _ in pols] if role == "supervisor" else None
    together = rollout_policies(env, pols, seeds, faults, 150, configs=configs, record_plant=True, peak_traces=traces)
    assert len(together) == len(pols)
    for j, (name, pol) in enumerate(pols):
        trace: list | None = [] if traces is not None else None
        alone = rollout_batch(
            env, pol, name, seeds, faults, 150, configs=configs, record_plant=True, peak_trace=trace, native=False
        )
        _assert_same_rows(together[j], alone, name)
        if traces is not None:
            _assert_same_traces(traces[j], trace)
    with pytest.raises(ValueError, match="one per policy"):
        rollout_policies(env, pols, seeds, faults, 150, configs=configs, peak_traces=[[]])
    # The analytic FTC and NoFTC part on the detected episodes, not on the others.
    outcomes = [(a["outcome"], b["outcome"]) for a, b in zip(together[0], together[2], strict=True)]
    assert ("detected", "missed") in outcomes and ("correct", "correct") in outcomes, outcomes
    env.close()


def test_random_policy_blocks_draw_what_step_by_step_draws_give():
    """RandomPolicy draws each stream's doubles in blocks: the actions equal the ones
    drawn a step at a time, across a block boundary, for every role."""
    from scara_fault.policies import RandomPolicy

    for role, width in (("supervisor", None), ("isolator", 3), ("controller", 3)):
        pol = RandomPolicy(seed=4, role=role, engage_prob=0.3)
        pol.reset_episodes([11, 12, 13])
        streams = [np.random.default_rng([4, s]) for s in (11, 12, 13)]
        obs = np.zeros((3, 48 if role == "isolator" else 46 if role == "supervisor" else 34))
        for _ in range(RandomPolicy._BLOCK + 5):
            action, _ = pol.predict(obs)
            u = np.stack([g.random(() if width is None else (width,)) for g in streams])
            want = (u < 0.3).astype(action.dtype) if role != "controller" else (2.0 * u - 1.0).astype(np.float32)
            np.testing.assert_array_equal(action, want)
