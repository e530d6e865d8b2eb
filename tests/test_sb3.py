"""stable-baselines3: check_env, PPO on the single env and on the native vector env,
and the train -> benchmark pipeline end to end. Skipped without the train extra,
unless SCARA_FAULT_REQUIRE_TRAIN=1 (CI sets it), where a missing extra fails."""

import json
import os
import warnings

import gymnasium as gym
import numpy as np
import pytest

if os.environ.get("SCARA_FAULT_REQUIRE_TRAIN") == "1":
    import stable_baselines3 as sb3
else:
    sb3 = pytest.importorskip("stable_baselines3")

from stable_baselines3.common.env_checker import check_env  # noqa: E402

import scara_fault  # noqa: E402,F401
from scara_fault._core import ROLES  # noqa: E402

SUPERVISOR_OBS = ROLES["supervisor"]["obs_dim"]
from scara_fault.benchmark import evaluate, summarize  # noqa: E402
from scara_fault.mlp import MLPPolicy  # noqa: E402
from scara_fault.sb3 import ScaraFaultSB3VecEnv  # noqa: E402
from scara_fault.train import train  # noqa: E402
from scara_fault.vector import ScaraFaultVectorEnv  # noqa: E402


@pytest.mark.parametrize("role", ["supervisor", "isolator", "controller"])
def test_sb3_check_env_passes(role):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make("ScaraFault-v0", role=role).unwrapped)


def test_ppo_trains_on_the_single_env_unmodified():
    env = gym.make("ScaraFault-v0", max_episode_steps=50)
    model = sb3.PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(128)
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert env.action_space.contains(int(action))


def test_sb3_vecenv_adapter_semantics():
    venv = ScaraFaultSB3VecEnv(4, max_episode_steps=3)
    venv.seed(5)
    obs = venv.reset()
    assert obs.shape == (4, SUPERVISOR_OBS)
    for _ in range(3):
        obs, rew, dones, infos = venv.step(np.zeros(4, dtype=np.int64))
    assert dones.all() and rew.dtype == np.float32
    assert all(i["TimeLimit.truncated"] and i["terminal_observation"].shape == (SUPERVISOR_OBS,) for i in infos)
    assert not np.array_equal(infos[0]["terminal_observation"], obs[0])  # obs is the next episode's first
    total = sum(infos[0][k] for k in ("reward_tracking", "reward_false_alarm", "reward_delay", "reward_control"))
    assert np.isclose(total, rew[0], rtol=1e-6)
    assert "alarm_time" not in infos[0]
    venv.close()
    truth = ScaraFaultSB3VecEnv(2, ground_truth=True)
    truth.reset()
    _, _, _, infos = truth.step(np.zeros(2, dtype=np.int64))
    assert {"alarm_time", "fault_onset", "engaged_joints", "isolated_joint"} <= set(infos[1])
    assert np.shape(infos[1]["engaged_joints"]) == (3,)
    truth.close()


def test_train_then_benchmark_end_to_end(tmp_path):
    out = train("ppo", timesteps=2048, num_envs=8, seed=3, out=tmp_path / "run", tensorboard=True)
    for name in ("model.zip", "policy.npz", "vecnormalize.pkl", "train.json"):
        assert (out / name).is_file(), name
    assert any((out / "tb").iterdir())
    a = evaluate(str(out / "policy.npz"), "paper")
    # The VecNormalize pickle next to the model is never loaded unasked.
    with pytest.raises(ValueError, match="vecnormalize.pkl sits next to model.zip"):
        evaluate(str(out / "model.zip"), "paper")
    b = evaluate(str(out / "model.zip"), "paper", vecnormalize="load")
    # The torch-free export acts exactly like the SB3 model on every episode.
    np.testing.assert_array_equal([e.engage_time for e in a], [e.engage_time for e in b])
    assert 0.0 <= summarize(a).metrics["score"][0] <= 100.0
    assert MLPPolicy.load(out / "policy.npz").role == "supervisor"
    # A model whose weights hold NaN is refused instead of scoring at random.
    import stable_baselines3 as sb3
    import torch

    model = sb3.PPO.load(out / "model.zip", device="cpu")
    with torch.no_grad():
        next(model.policy.parameters()).fill_(float("nan"))
    model.save(tmp_path / "nan" / "model.zip")
    with pytest.raises(ValueError, match="weights are not finite"):
        evaluate(str(tmp_path / "nan" / "model.zip"), "paper")
    with pytest.raises(ValueError, match="training seeds"):
        train("ppo", timesteps=10, seed=10**9, out=tmp_path / "bad")
    with pytest.raises(ValueError, match=r"'dqn' cannot train the 'isolator' role \(MultiBinary actions\)"):
        train("dqn", role="isolator", timesteps=10, out=tmp_path / "bad")
    with pytest.raises(ValueError, match=r"'sac' cannot train the 'supervisor' role \(Discrete actions\)"):
        train("sac", timesteps=10, out=tmp_path / "bad")
    with pytest.raises(ValueError, match="controller role trains on reward='tracking'"):
        train("sac", role="controller", reward="score", timesteps=10, out=tmp_path / "bad")
    with pytest.raises(ValueError, match="lr_schedule = 'linear' is a PPO recipe"):
        train("sac", role="controller", lr_schedule="linear", timesteps=10, out=tmp_path / "bad")


def test_dqn_recipe_runs(tmp_path):
    out = train("dqn", timesteps=1200, num_envs=4, seed=1, out=tmp_path / "dqn", tensorboard=False)
    pol = MLPPolicy.load(out / "policy.npz")
    a, _ = pol.predict(np.zeros((2, SUPERVISOR_OBS)))
    assert a.shape == (2,) and set(np.unique(a)) <= {0, 1}


def test_ppo_isolator_recipe_runs(tmp_path):
    # SB3 hands MultiBinary float actions to the env; the isolator accepts them.
    out = train("ppo", role="isolator", timesteps=1024, num_envs=4, seed=2, out=tmp_path / "iso", tensorboard=False)
    pol = MLPPolicy.load(out / "policy.npz")
    assert pol.role == "isolator"
    eps = evaluate(str(out / "policy.npz"), "paper", role="isolator")
    outcomes = {"correct", "false_alarm", "detected", "premature", "missed"}
    assert eps and all(e.outcome in outcomes for e in eps)
    # initial_action_bias starts every joint's logit low (name nothing at first).
    biased = train(
        "ppo", role="isolator", timesteps=512, num_envs=4, seed=2, out=tmp_path / "b", tensorboard=False,
        initial_action_bias=-5.0,
    )  # fmt: skip
    assert np.all(MLPPolicy.load(biased / "policy.npz").biases[-1] < -4.0)
    assert json.loads((biased / "train.json").read_text())["initial_action_bias"] == -5.0
    # The supervisor's Discrete(2) head starts as logits (0, -5): engage with p = 0.7 %.
    sup = train("ppo", timesteps=512, num_envs=4, seed=2, out=tmp_path / "s", tensorboard=False)
    b = MLPPolicy.load(sup / "policy.npz").biases[-1]
    assert b.shape == (2,) and b[1] - b[0] < -4.0
    assert json.loads((sup / "train.json").read_text())["initial_action_bias"] == -5.0
    with pytest.raises(ValueError, match="engage logits of a PPO/RecurrentPPO supervisor or isolator"):
        train("dqn", initial_action_bias=-5.0, timesteps=10, out=tmp_path / "bad")


def test_score_reward_recipe_with_history_runs(tmp_path):
    """The RL supervisor recipe of experiments/rl_agents.py: PPO on the score reward,
    healthy/faulty 50/50, stacked observations, a suite's env configuration."""
    out = train(
        "ppo",
        timesteps=1024,
        num_envs=4,
        seed=5,
        out=tmp_path / "score",
        tensorboard=False,
        reward="score",
        suite="standard-v2",
        history=3,
        checkpoint_every=512,
        lr_schedule="linear",
    )
    meta = json.loads((out / "train.json").read_text())
    assert meta["env_kwargs"] == {"healthy_prob": 0.5, "reward_mode": "score"} and meta["history"] == 3
    assert meta["lr_schedule"] == "linear"
    assert sorted((out / "checkpoints").glob("ppo_vecnormalize_*_steps.pkl"))  # curves need them
    eps = evaluate(str(out / "policy.npz"), "paper")  # the history the export records
    assert eps and all(0.0 <= e.score <= 100.0 for e in eps)
    zipped = evaluate(str(out / "model.zip"), "paper", vecnormalize="load")  # from train.json
    np.testing.assert_array_equal([e.engage_time for e in zipped], [e.engage_time for e in eps])  # NaN: never
    with pytest.raises(ValueError, match="observations of"):
        evaluate(str(out / "policy.npz"), "paper", history=1)  # the wrong history is refused, not scored
    with pytest.raises(ValueError, match="reward"):
        train("ppo", timesteps=10, out=tmp_path / "bad", reward="tracking-ish")
    with pytest.raises(ValueError, match="lr_schedule"):
        train("ppo", timesteps=10, out=tmp_path / "bad", lr_schedule="cosine")


def _same_actions(a, b, role, history, steps=120):
    """Two policies act alike on a vector env driven by ``b`` (recurrent state carried)."""
    env = ScaraFaultVectorEnv(num_envs=6, role=role, history=history, max_episode_steps=60)
    obs, _ = env.reset(seed=11)
    sa = sb = None
    start = np.ones(6, dtype=bool)
    for _ in range(steps):
        x, sa = a.predict(obs, state=sa, episode_start=start, deterministic=True)
        y, sb = b.predict(obs, state=sb, episode_start=start, deterministic=True)
        if role == "controller":
            np.testing.assert_allclose(np.asarray(x, dtype=np.float64), y, atol=1e-5)
        else:
            np.testing.assert_array_equal(np.asarray(x).astype(np.int64), np.asarray(y).astype(np.int64))
        obs, _, term, trunc, _ = env.step(y)
        start = term | trunc  # both policies see the same episode starts
    env.close()


@pytest.mark.parametrize(
    ("algo", "role", "steps"),
    [
        ("recurrent-ppo", "supervisor", 1024),
        ("recurrent-ppo", "isolator", 1024),
        ("ppo", "controller", 1024),
        ("sac", "controller", 5600),
        ("td3", "controller", 5600),
    ],
)
def test_every_recipe_trains_exports_and_evaluates(tmp_path, algo, role, steps):
    """Each (algorithm, role) recipe of ``scara-fault train`` beyond the PPO/DQN
    supervisor and PPO isolator above: trains (off-policy: past ``learning_starts``,
    so gradient steps run), its torch-free ``policy.npz`` acts like ``model.zip``, and
    the benchmark runs it in its role."""
    from scara_fault.mlp import load_npz
    from scara_fault.registry import load_policy

    history = 1 if algo == "recurrent-ppo" else 2
    out = train(
        algo, role=role, timesteps=steps, num_envs=4, seed=4, out=tmp_path / algo, tensorboard=False, history=history
    )
    meta = json.loads((out / "train.json").read_text())
    assert (meta["algo"], meta["role"], meta["history"]) == (algo, role, history)
    npz = load_npz(out / "policy.npz", role)
    _, zipped = load_policy(str(out / "model.zip"), role, vecnormalize="load")
    _same_actions(zipped, npz, role, history)
    eps = evaluate(str(out / "policy.npz"), "paper", role=role)
    assert len(eps) > 0
    if role == "controller":
        assert all(np.isfinite([e.rmse_q1, e.rmse_q2, e.rmse_q3, e.episode_return]).all() for e in eps)
    else:
        assert all(0.0 <= e.score <= 100.0 for e in eps)


def _rl_agents():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "experiments" / "rl_agents.py"
    spec = importlib.util.spec_from_file_location("rl_agents", path)
    rl = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rl)
    return rl


def test_rl_agents_statistics():
    """experiments/rl_agents.py's rows and paired differences, from scara_fault.stats."""
    rl = _rl_agents()
    healthy = np.array([True, True, False, False, False, False])
    scores = np.array([100.0, 0.0, 100.0, 50.0, 50.0, 0.0])
    assert rl.composite(scores, healthy) == 0.5 * 50.0 + 0.5 * 50.0
    # The paired differences against both classical baselines resample the same episodes for all.
    ref = {"role": "supervisor", "scores": [scores.tolist()], "healthy": healthy.tolist()}
    better = np.minimum(scores + 10.0, 100.0)  # +10 wherever there is room: faulty 100->100, 50->60, 0->10
    worse = np.maximum(scores - 10.0, 0.0)
    rows = {"analytic-adaptive": ref, "analytic-calibrated": {**ref, "scores": [worse.tolist()]}}
    results = {"suites": {"s": {**rows, "x": {**ref, "scores": [better.tolist()] * 2}}}}
    rl.add_paired_differences(results)
    x = results["suites"]["s"]["x"]
    point, lo, hi = x["minus_guaranteed"]
    assert point == rl.composite(better, healthy) - rl.composite(scores, healthy) > 0 and 0 < lo <= point <= hi
    assert x["minus_calibrated"][0] == rl.composite(better, healthy) - rl.composite(worse, healthy)
    assert x["improvement_over_guaranteed"][0] == 1.0  # both seeds beat the deterministic baseline
    assert "minus_guaranteed" not in results["suites"]["s"]["analytic-adaptive"]
    # Two identical seeds carry no more information than one: the one-seed interval.
    one = {"suites": {"s": {**rows, "x": {**ref, "scores": [better.tolist()]}}}}
    rl.add_paired_differences(one)
    np.testing.assert_allclose(one["suites"]["s"]["x"]["minus_guaranteed"], x["minus_guaranteed"], rtol=1e-12)
    assert rl.recipe_name("ppo", "supervisor", "hard-v2", 8, 2_000_000, "linear") == "ppo-score-hard-v2-h8-2000k-lin"
    assert rl.recipe_name("sac", "controller", "standard-v2", 1, 500_000) == "sac-controller-standard-v2-h1-500k"
    assert rl.recipe_name("ppo", "supervisor", "standard-v3", 8, 10_000_000, recipe="fast") == (
        "ppo-score-standard-v3-h8-10000k-fast"
    )
    # A controller on the prior has its own name (not the supervisor prior's).
    assert rl.recipe_name("ppo", "controller", "standard-v3", 8, 10_000_000, prior="analytic", recipe="fast") == (
        "ppo-controller-plus-analytic-standard-v3-h8-10000k-fast"
    )


def test_rl_agents_evaluates_only_whole_recipes(tmp_path, monkeypatch, capsys):
    """``evaluate`` and ``ship`` see a recipe only with its protocol's 5 finished seeds
    (a half-trained recipe is left out, saying so), and refuse seeds whose records
    disagree on anything but the seed and what training measured."""
    rl = _rl_agents()
    monkeypatch.setattr(rl, "ROOT", tmp_path)

    def run(name: str, seed: int, **extra) -> None:
        d = tmp_path / f"{name}-s{seed}"
        d.mkdir()
        (d / "model.zip").write_bytes(b"")
        meta = {"role": "supervisor", "timesteps": 10, "seed": seed, "train_seconds": seed + 1.0, **extra}
        (d / "train.json").write_text(json.dumps(meta))

    for seed in range(5):
        run("whole", seed)
    for seed in range(3):
        run("half", seed)
    (tmp_path / "half-s9").mkdir()  # still training: no model.zip yet
    recipes, meta = rl._recipes()
    assert list(recipes) == ["whole"] and len(recipes["whole"]) == 5 and meta["whole"]["seed"] == 0
    assert "left out half: 3 finished seed(s), the protocol needs 5" in capsys.readouterr().out
    assert set(rl._recipes(min_seeds=3)[0]) == {"half", "whole"}
    run("whole", 5, timesteps=20)
    with pytest.raises(SystemExit, match=r"whole-s5 and whole-s0 differ in \['timesteps'\]"):
        rl._recipes()


def test_rl_agents_rescore_reads_the_folder_and_writes_the_report(tmp_path, monkeypatch):
    """``rl_agents.py rescore``: every committed model of a recipe (ordered by seed
    number), scored with its train.json's role and history, the paired differences, and
    the report with the version; a recipe whose seeds disagree is refused. (The scoring
    itself is the benchmark's, tested elsewhere: stood in for here.)"""
    import argparse
    import gzip

    import scara_fault.suites as suites

    rl = _rl_agents()
    (tmp_path / "models").mkdir()
    (tmp_path / "train").mkdir()
    for seed in (1000, 0, 200):
        (tmp_path / "models" / f"r-s{seed}.npz").write_bytes(b"")
        meta = {"role": "supervisor", "history": 8, "timesteps": 10, "algo": "ppo"}
        (tmp_path / "train" / f"r-s{seed}.json").write_text(json.dumps(meta))

    class Episode:  # what the rows read of an EpisodeMetrics
        def __init__(self, score: float) -> None:
            self.score = score

    healthy = np.array([True, False])
    seen = []

    def metrics(policy, suite, role, history, **kw):
        seen.append((os.path.basename(policy), suite, role, history))
        return [Episode(100.0), Episode(10.0 * len(seen))]

    def baselines(roles):
        assert roles == {"supervisor"}  # the recipes' roles, whose baselines the rows pair with
        row = {**rl.supervising_row([[Episode(100.0), Episode(0.0)]], healthy, "supervisor"), "role": "supervisor"}
        return {"suites": {sid: {"analytic-adaptive": row} for sid in rl.SUITES}, "controller": {}, "curves": {}}

    monkeypatch.setattr(rl, "_metrics", metrics)
    monkeypatch.setattr(rl, "_healthy_mask", lambda suite, role: healthy)
    monkeypatch.setattr(rl, "evaluate_baselines", baselines)
    monkeypatch.setattr(suites, "get_suite", lambda sid: sid)
    rl.cmd_rescore(argparse.Namespace(results=str(tmp_path)))
    assert seen[:3] == [(f"r-s{s}.npz", rl.SUITES[0], "supervisor", 8) for s in (0, 200, 1000)]
    out = json.loads(gzip.decompress((tmp_path / "rescored.json.gz").read_bytes()))
    assert out["scara_fault_version"] == scara_fault.__version__
    row = out["suites"][rl.SUITES[0]]["r"]
    assert row["runs"] == 3 and row["per_seed"] == [55.0, 60.0, 65.0]
    assert row["minus_guaranteed"][0] == pytest.approx(60.0 - 50.0)
    report = (tmp_path / "rescored.md").read_text()
    assert report.startswith(f"Scored with scara-fault {scara_fault.__version__}") and "| r |" in report
    (tmp_path / "train" / "r-s200.json").write_text(json.dumps({"role": "supervisor", "history": 4, "timesteps": 10}))
    with pytest.raises(SystemExit, match="one role and history"):
        rl.cmd_rescore(argparse.Namespace(results=str(tmp_path)))


def test_rl_agents_rescore_scores_controller_recipes_against_eq17(tmp_path, monkeypatch):
    """``rescore`` on a controller recipe: its rows go to the controller table, paired
    with the analytic controller (the scoring stood in for, as above)."""
    import argparse
    from types import SimpleNamespace

    import scara_fault.suites as suites

    rl = _rl_agents()
    (tmp_path / "models").mkdir()
    (tmp_path / "train").mkdir()
    for seed in (0, 1000):
        (tmp_path / "models" / f"c-s{seed}.npz").write_bytes(b"")
        meta = {"role": "controller", "history": 8, "timesteps": 10, "algo": "ppo"}
        (tmp_path / "train" / f"c-s{seed}.json").write_text(json.dumps(meta))
    healthy = np.array([True, False, False])

    def episodes(ret):
        return [SimpleNamespace(episode_return=r, diverged=False, rmse_q1=0.1, rmse_q2=0.1, rmse_q3=0.1) for r in ret]

    def baselines(roles):
        assert roles == {"supervisor", "controller"}
        row = rl.controller_row([episodes([-10.0, -20.0, -30.0])], healthy)
        return {
            "suites": {sid: {} for sid in rl.SUITES},
            "controller": {sid: {"analytic-adaptive": row} for sid in rl.SUITES},
            "curves": {},
        }

    monkeypatch.setattr(rl, "_metrics", lambda policy, suite, role, history, **kw: episodes([-11.0, -22.0, -33.0]))
    monkeypatch.setattr(rl, "_healthy_mask", lambda suite, role: healthy)
    monkeypatch.setattr(rl, "evaluate_baselines", baselines)
    monkeypatch.setattr(suites, "get_suite", lambda sid: sid)
    rl.cmd_rescore(argparse.Namespace(results=str(tmp_path)))
    out = json.loads(gzip_read(tmp_path / "rescored.json.gz"))
    row = out["controller"][rl.SUITES[0]]["c"]
    assert row["runs"] == 2 and row["return_minus_analytic"][0] == pytest.approx(-2.0)
    assert "| c | 2 |" in (tmp_path / "rescored.md").read_text()


def gzip_read(path):
    import gzip

    return gzip.decompress(path.read_bytes())


def test_learned_controllers_are_paired_with_eq17_episode_by_episode():
    """rl_agents: a controller row's return and post-fault RMSE minus the analytic
    controller's, paired over the shared episodes and the seeds; a higher return and a
    lower RMSE count as better; copies of the baseline differ by exactly 0."""
    from types import SimpleNamespace

    rl = _rl_agents()
    rng = np.random.default_rng(0)
    healthy = np.arange(40) % 2 == 0

    def runs(shift):
        out = []
        for _ in range(3):
            ret, rmse = rng.normal(-100.0, 5.0, 40) + shift, rng.uniform(0.01, 0.02, 40) - shift * 1e-4
            fields = {"episode_return": ret, "diverged": np.zeros(40, bool)}
            fields |= {f"rmse_q{j}": rmse for j in (1, 2, 3)}
            out.append([SimpleNamespace(**{k: v[i] for k, v in fields.items()}) for i in range(40)])
        return out

    base = rl.controller_row(runs(0.0)[:1], healthy)
    copy = {k: v for k, v in base.items()}
    better = rl.controller_row(runs(20.0), healthy)
    results = {"controller": {"s": {"analytic-adaptive": base, "copy": copy, "better": better}}}
    rl.add_controller_differences(results)
    assert "return_minus_analytic" not in base
    assert copy["return_minus_analytic"] == (0.0, 0.0, 0.0)
    lo = better["return_minus_analytic"][1]
    assert lo > 0 and better["return_improvement"][0] == 1.0
    assert better["rmse_q1_minus_analytic"][2] < 0 and better["rmse_q1_improvement"][0] == 1.0
    assert "return minus eq. 17" in rl.markdown({"suites": {}, **results})


def test_controller_on_the_analytic_prior_is_eq17_until_the_alarm(tmp_path):
    """``train(role="controller", prior="analytic")``: the executed correction is eq.
    17's plus a residual that acts only while the adaptive laws run; the files record
    the prior, so the benchmark loads an AnalyticPlus (from the .npz and the .zip alike)
    whose healthy episodes without an alarm track exactly as the analytic FTC's."""
    from scara_fault import AnalyticPlus
    from scara_fault.registry import load_policy

    out = train(
        "ppo", role="controller", timesteps=1024, num_envs=4, seed=3, out=tmp_path / "c", tensorboard=False,
        history=2, prior="analytic",
    )  # fmt: skip
    assert json.loads((out / "train.json").read_text())["prior"] == "analytic"
    assert isinstance(load_policy(str(out / "policy.npz"), "controller")[1], AnalyticPlus)
    ours = evaluate(str(out / "policy.npz"), "paper", role="controller", history=2)
    base = evaluate("analytic-adaptive", "paper", role="controller")
    quiet = [i for i, b in enumerate(base) if b.healthy and np.isnan(b.engage_time)]
    assert quiet, "the paper suite has healthy episodes without an alarm"
    for i in quiet:
        assert ours[i].episode_return == base[i].episode_return
    assert any(a.episode_return != b.episode_return for a, b in zip(ours, base, strict=True))
    # --initial-log-std starts the controller's Gaussian narrower (recorded; one PPO
    # update of 1024 steps moves it little).
    narrow = train(
        "ppo", role="controller", timesteps=1024, num_envs=4, seed=3, out=tmp_path / "n", tensorboard=False,
        history=2, prior="analytic", initial_log_std=-2.0,
    )  # fmt: skip
    assert json.loads((narrow / "train.json").read_text())["initial_log_std"] == -2.0
    from stable_baselines3 import PPO

    log_std = PPO.load(narrow / "model.zip", device="cpu").policy.log_std.detach().numpy()
    assert np.all(np.abs(log_std + 2.0) < 0.1), log_std
    bad_cases = (
        ({"role": "supervisor"}, "sets the Gaussian policy"),
        ({"initial_log_std": 5.0}, r"\[-10, 2\]"),
        ({"initial_log_std": "-2"}, r"initial_log_std = '-2': expected a finite value"),
    )
    for bad, match in bad_cases:
        with pytest.raises(ValueError, match=match):
            train("ppo", **{"role": "controller", "initial_log_std": -2.0, "timesteps": 10, **bad}, out=tmp_path / "x")
    # The .zip runs in float32 torch, the .npz in float64 NumPy: close, not equal.
    assert isinstance(load_policy(str(out / "model.zip"), "controller", vecnormalize="load")[1], AnalyticPlus)
    zipped = evaluate(str(out / "model.zip"), "paper", role="controller", vecnormalize="load")
    np.testing.assert_allclose([e.episode_return for e in zipped], [e.episode_return for e in ours], rtol=1e-3)


def test_analytic_prior_recipe_only_adds_engagements(tmp_path):
    """``train(prior="analytic")``: the env engages when the analytic FTC or the agent
    does; the files record it, so the benchmark loads an AnalyticOr that engages no
    later than the analytic FTC on any episode, from the .npz and the .zip alike."""
    from scara_fault import AnalyticOr
    from scara_fault.registry import load_policy

    out = train(
        "ppo", timesteps=1024, num_envs=4, seed=3, out=tmp_path / "p", tensorboard=False, reward="score", history=2,
        prior="analytic",
    )  # fmt: skip
    assert json.loads((out / "train.json").read_text())["prior"] == "analytic"
    assert isinstance(load_policy(str(out / "policy.npz"))[1], AnalyticOr)
    ours = evaluate(str(out / "policy.npz"), "paper")
    base = evaluate("analytic-adaptive", "paper")
    for a, b in zip(ours, base, strict=True):
        assert np.isnan(b.engage_time) or a.engage_time <= b.engage_time
    zipped = evaluate(str(out / "model.zip"), "paper", vecnormalize="load")
    np.testing.assert_array_equal([e.engage_time for e in zipped], [e.engage_time for e in ours])
    # A checkpoint scored by experiments/rl_agents.py (curves, selection) keeps its prior.
    import shutil

    ckpt = out / "checkpoints"
    ckpt.mkdir(exist_ok=True)
    shutil.copy(out / "model.zip", ckpt / "ppo_1024_steps.zip")
    shutil.copy(out / "vecnormalize.pkl", ckpt / "ppo_vecnormalize_1024_steps.pkl")
    pol = _rl_agents()._as_policy_dir(ckpt / "ppo_1024_steps.zip", ckpt / "ppo_vecnormalize_1024_steps.pkl", tmp_path)
    assert isinstance(load_policy(str(pol), vecnormalize="load")[1], AnalyticOr)
    with pytest.raises(ValueError, match="prior = 'analytic' in role 'isolator': expected None or one of"):
        train("ppo", role="isolator", prior="analytic", timesteps=10, out=tmp_path / "bad")
    with pytest.raises(ValueError, match="is a 'supervisor' policy, not a 'isolator' one"):
        load_policy(str(out / "policy.npz"), "isolator")


@pytest.mark.parametrize("role", ["supervisor", "isolator"])
def test_training_from_defaults_does_not_collapse_to_always_engage(tmp_path, role):
    """200k steps of the fast recipe from the default engage logit (-5): the policy does
    not end in "always engage" on healthy validation episodes. (At logit 0, p = 1/2 per
    step, the isolator trained so raises false alarms in about half of them.)"""
    from scara_fault.suites import get_suite
    from scara_fault.train import ENGAGE_BIAS

    out = train(
        "ppo",
        role=role,
        timesteps=200_000,
        recipe="fast",
        reward="score",
        suite="standard-v2",
        out=tmp_path / role,
        tensorboard=False,
        checkpoint_every=10**9,
    )
    meta = json.loads((out / "train.json").read_text())
    assert meta["initial_action_bias"] == ENGAGE_BIAS and meta["recipe"] == "fast" and meta["num_envs"] == 256
    assert meta["torch_threads"] == 1 and meta["hyperparameters"]["batch_size"] == 4096
    from scara_fault.study import kernel_build

    assert meta["scara_fault_version"] == scara_fault.__version__ and meta["kernel_build"] == kernel_build()
    eps = evaluate(str(out / "policy.npz"), get_suite("standard-v2", split="validation"), role=role)
    healthy = [e for e in eps if e.healthy]
    alarms = np.mean([e.outcome == "false_alarm" for e in healthy])
    assert len(healthy) >= 100 and alarms < 0.2, f"{role}: false alarms in {alarms:.0%} of healthy episodes"


def test_train_refuses_bad_recipe_options(tmp_path):
    with pytest.raises(ValueError, match="recipe"):
        train("ppo", timesteps=10, out=tmp_path / "bad", recipe="turbo")
    with pytest.raises(ValueError, match="torch_threads"):
        train("ppo", timesteps=10, out=tmp_path / "bad", torch_threads=0)
    with pytest.raises(ValueError, match="initial_action_bias"):
        train("sac", role="controller", timesteps=10, out=tmp_path / "bad", initial_action_bias=-5.0)
    with pytest.raises(ValueError, match="initial_action_bias"):
        train("ppo", timesteps=10, out=tmp_path / "bad", initial_action_bias=float("nan"))
    with pytest.raises(ValueError, match="recipe = 'fast'"):
        train("sac", role="controller", timesteps=10, out=tmp_path / "bad", recipe="fast")


def test_an_rl_alone_model_records_its_observation_and_runs_everywhere(tmp_path):
    """observation="measurements": the files record it, and the benchmark, a study and
    load_policy build that observation for the policy (the baselines beside it keep
    theirs); a prior, which reads the residuals, is refused."""
    from test_study import spec_text

    from scara_fault.registry import policy_observation
    from scara_fault.study import parse_spec, read_results, run_study

    out = train(
        "ppo",
        timesteps=1024,
        num_envs=4,
        seed=6,
        out=tmp_path / "raw",
        tensorboard=False,
        reward="score",
        history=2,
        observation="measurements",
    )
    meta = json.loads((out / "train.json").read_text())
    assert meta["observation"] == "measurements" and "observation" not in meta["env_kwargs"]
    npz = str(out / "policy.npz")
    assert policy_observation(npz) == policy_observation(str(out / "model.zip")) == "measurements"
    eps = evaluate(npz, "paper")
    assert eps and all(0.0 <= e.score <= 100.0 for e in eps)
    with pytest.raises(ValueError, match="observations of"):
        evaluate(npz, "paper", observation="diagnostic")  # the wrong layout is refused, not scored
    spec = spec_text(16, 8).replace(
        'policies = ["analytic-adaptive", "noftc"]', f'policies = ["analytic-adaptive", "{npz}"]'
    )
    run_study(parse_spec(spec), tmp_path / "study", progress=False)
    t = read_results(tmp_path / "study")
    assert t.num_rows == 32 and len(set(t.column("policy").to_pylist())) == 2
    with pytest.raises(ValueError, match="observation"):
        train("ppo", timesteps=10, out=tmp_path / "bad", prior="analytic", observation="measurements")
    with pytest.raises(ValueError, match="observation"):
        train("ppo", timesteps=10, out=tmp_path / "bad", observation="raw")


def test_a_joint_set_isolator_on_the_isolation_reward_trains_exports_and_evaluates(tmp_path):
    """isolator_action="joint_set" + reward="isolation_score": the engage logits start at
    the supervisor's rate (none at 0, each of the 7 sets at ENGAGE_BIAS - ln 7), the npz
    names joints (output "joint_set") exactly as the zip does, in the default
    MultiBinary env the benchmark builds."""
    from scara_fault.mlp import load_npz
    from scara_fault.train import ENGAGE_BIAS

    out = train(
        "ppo",
        role="isolator",
        timesteps=1024,
        num_envs=4,
        seed=7,
        out=tmp_path / "js",
        tensorboard=False,
        reward="isolation_score",
        isolator_action="joint_set",
        history=2,
    )
    meta = json.loads((out / "train.json").read_text())
    assert (meta["isolator_action"], meta["reward"]) == ("joint_set", "isolation_score")
    assert meta["env_kwargs"]["reward_mode"] == "isolation_score"
    npz = str(out / "policy.npz")
    pol = load_npz(npz)
    assert pol.output == "joint_set"
    with np.load(npz) as z:
        bias = z[f"b{int(z['layers']) - 1}"]
    assert bias.shape == (8,) and abs(bias[0]) < 0.05
    np.testing.assert_allclose(bias[1:], ENGAGE_BIAS - np.log(7.0), atol=0.05)
    a = evaluate(npz, "paper", role="isolator")
    b = evaluate(str(out / "model.zip"), "paper", role="isolator", vecnormalize="load")
    assert [e.engage_time for e in a] == pytest.approx([e.engage_time for e in b], nan_ok=True)
    assert [e.isolation for e in a] == [e.isolation for e in b]
    with pytest.raises(ValueError, match="isolation_score"):
        train("ppo", timesteps=10, out=tmp_path / "bad", reward="isolation_score")
    with pytest.raises(ValueError, match="joint_set"):
        train("sac", role="controller", timesteps=10, out=tmp_path / "bad", isolator_action="joint_set")
