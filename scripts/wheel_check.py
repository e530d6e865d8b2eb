"""What a user gets from a plain ``pip install`` of the wheel, checked with clients nobody
here wrote. Run by ``scripts/wheel_check.sh`` in a clean venv, from a folder outside the
repository (so nothing of the checkout is importable).

Stage ``core`` (the wheel and its own dependencies only, no matplotlib): every Python
snippet of the README and of the docs pages as written and their runnable shell
commands (the pages named on the command line); ``gym.make`` of
every registered id; Gymnasium's ``check_env`` for every role; ``make_vec`` with
Gymnasium's vector wrappers; ``scara-fault benchmark`` writing its tables without
matplotlib.

Stage ``clients`` (after ``pip install stable-baselines3 torchrl moviepy skrl`` and
``pufferlib-core``, the latter without its dependencies: it pins another torch): SB3's
``check_env`` for every role; a few thousand steps of SB3 PPO on the supervisor and the
isolator and SAC on the controller; TorchRL ``GymEnv(id)`` with ``check_env_specs`` for
every role; skrl and PufferLib over the native vector env; a CleanRL-style PPO
(``scripts/cleanrl_style_ppo.py``) in a fresh process that knows only ``--env-id``,
sending raw Gaussian samples; Tianshou 2's PPO (its own
vector env, collector and trainer) on every role; ``RecordVideo`` writing a file.

Stage ``rllib`` (last: ``ray[rllib]`` pins gymnasium 1.2.2, so the wheel also runs on
that Gymnasium): RLlib's PPO, one training iteration per role, its env runner a Ray
worker process that makes the env from the module-prefixed id alone.
"""

from __future__ import annotations

import functools
import re
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROLES = ("supervisor", "isolator", "controller")
# README shell lines that need something a plain install does not have, or take long.
SKIP = {
    "train ": "2M timesteps (training is checked in the clients stage with a few thousand)",
    "rl_agents.py": "hours of training (every recipe is smoke-tested by the test suite)",
    "SPEC": "a placeholder",
    "runs/ppo": "needs a trained model",
    "runs/tutorial": "needs the tutorial's trained models",
    "my_pkg": "a placeholder module",
    "mass_mismatch": "100000 episodes (the small study is run instead)",
    "--suite hard --out": "the same command as the standard one, for two suites",
    "--out docs/results": "the results page's regeneration (minutes; the benchmark runs in the quickstart's command)",
}


def step(name: str) -> None:
    print(f"[wheel-check] {name}", flush=True)


def readme_blocks(pages: list[Path], lang: str) -> list[tuple[str, str]]:
    """The ``lang`` code blocks of the pages (the README and the docs pages), each with
    where it comes from."""
    out = []
    for page in pages:
        for i, b in enumerate(re.findall(rf"^```{lang}\n(.*?)^```", page.read_text(), flags=re.S | re.M)):
            out.append((f"{page.name} {lang} block {i + 1}", b))
    return out


def core(pages: list[Path]) -> None:
    import gymnasium as gym
    import numpy as np
    from gymnasium.utils.env_checker import check_env

    import scara_fault

    assert "site-packages" in scara_fault.__file__, f"not the installed wheel: {scara_fault.__file__}"
    # README snippets and commands name the shipped models, which are in the wheel.
    assert sorted(scara_fault.packaged_models()) == [
        "ppo-controller-plus-analytic-v3",
        "ppo-isolator-standard",
        "ppo-isolator-v3",
        "ppo-or-analytic-hard",
        "ppo-or-analytic-standard",
        "ppo-or-analytic-v3",
        "ppo-supervisor-standard",
        "sac-controller-standard",
    ], scara_fault.packaged_models()
    assert "site-packages" in str(scara_fault.packaged_models()["sac-controller-standard"])
    for where, block in readme_blocks(pages, "python"):
        step(f"python snippet: {where}")
        exec(compile(block, where, "exec"), {"__name__": "__readme__"})
    ran: set[str] = set()
    for where, block in readme_blocks(pages, "sh"):
        for line in block.splitlines():
            cmd = line.split("#")[0].strip()
            if not cmd.startswith("scara-fault "):
                continue
            if cmd in ran:  # the README and a page show the same command: run it once
                step(f"command already run: {cmd} ({where})")
                continue
            ran.add(cmd)
            why = next((w for k, w in SKIP.items() if k in cmd), None)
            if why:
                step(f"command skipped ({why}): {cmd} ({where})")
                continue
            step(f"command: {cmd} ({where})")
            t0 = time.perf_counter()
            subprocess.run(shlex.split(cmd), check=True)
            print(f"    ok in {time.perf_counter() - t0:.1f} s")
    step("scara-fault --version / examples")
    res = subprocess.run(["scara-fault", "--version"], check=True, capture_output=True, text=True)
    assert "kernel built from commit" in res.stdout and "sha256" in res.stdout, res.stdout
    print("    " + res.stdout.strip())
    subprocess.run(["scara-fault", "examples", "--out", "ex"], check=True)
    assert Path("ex/studies/small.toml").is_file()
    step("benchmark without matplotlib writes its tables")
    try:
        import matplotlib  # noqa: F401

        raise AssertionError("matplotlib must not be installed in the core stage")
    except ImportError:
        pass
    res = subprocess.run(
        ["scara-fault", "benchmark", "--suite", "paper", "--out", "nomatplotlib", "--quiet"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "matplotlib is not installed" in res.stderr, res.stderr
    for f in ("summary.md", "summary.csv", "episodes.csv"):
        assert Path("nomatplotlib", f).is_file(), f
    step("report without matplotlib writes report.md")
    res = subprocess.run(["scara-fault", "report", "out/s"], capture_output=True, text=True, check=True)
    assert Path("out/s/report.md").is_file() and "plots not drawn" in Path("out/s/report.md").read_text()
    assert not list(Path("out/s").glob("*.png")), "no matplotlib, no plots"
    step("gym.make of every registered id; Gymnasium check_env for every role")
    for env_id in scara_fault.ENV_IDS:
        env = gym.make(env_id)
        env.reset(seed=0)
        env.step(env.action_space.sample())
        check_env(env.unwrapped, skip_render_check=True)
        env.close()
    step("Gymnasium's check_env in every declared render mode, no extras installed")
    for env_id in scara_fault.ENV_IDS:
        env = gym.make(env_id)
        assert "human" not in env.metadata["render_modes"], "human rendering needs matplotlib, not installed here"
        check_env(env.unwrapped)  # makes and resets the env in every declared render mode
        env.close()
    step("module-prefixed ids and unclipped controller actions from a fresh process (CleanRL's --env-id)")
    fresh = (
        "import gymnasium as gym, numpy as np\n"
        "for env_id in ('scara_fault:ScaraFault-v0', 'scara_fault:ScaraFaultController-v0'):\n"
        "    env = gym.make(env_id)\n"
        "    env.reset(seed=0)\n"
        "    for _ in range(20):\n"
        "        env.step(np.random.default_rng(0).normal(0, 2, env.action_space.shape) "
        "if env.action_space.shape else 0)\n"
        "venv = gym.make_vec('scara_fault:ScaraFaultController-v0', num_envs=4)\n"
        "venv.reset(seed=0)\n"
        "venv.step(np.full((4, 3), -1.335))\n"
        "print('fresh ok')\n"
    )
    res = subprocess.run([sys.executable, "-c", fresh], capture_output=True, text=True, check=True)
    assert "fresh ok" in res.stdout, res.stdout + res.stderr
    step("the native vector env pickles mid-episode and continues bit for bit")
    import copy
    import pickle

    venv = gym.make_vec("ScaraFault-v0", num_envs=4)
    venv.reset(seed=5)
    for _ in range(30):
        venv.step(np.zeros(4, dtype=np.int64))
    twin = pickle.loads(pickle.dumps(venv))
    deep = copy.deepcopy(venv)
    for _ in range(120):
        a = np.ones(4, dtype=np.int64)
        outs = [v.step(a) for v in (venv, twin, deep)]
        for o in outs[1:]:
            assert all(np.array_equal(x, y) for x, y in zip(outs[0][:4], o[:4], strict=True))
    step("info parity: the native vector env with ground_truth='all' reports the single env's keys and values")
    single = gym.make("ScaraFault-v0", ground_truth=True)
    _, sinfo = single.reset(seed=11)
    *_, sinfo = single.step(0)
    allv = gym.make_vec("ScaraFault-v0", num_envs=1, ground_truth="all")
    allv.reset(seed=11)
    *_, vinfo = allv.step(np.zeros(1, dtype=np.int64))
    missing = sorted(set(sinfo) - set(vinfo))
    assert not missing, missing
    for k, v in sinfo.items():
        assert np.array_equal(np.asarray(vinfo[k])[0], np.asarray(v), equal_nan=True), k
    print(f"    {len(sinfo)} keys, equal values")
    step("--suite standard-v1 stays loadable")
    res = subprocess.run(
        ["scara-fault", "benchmark", "--suite", "standard-v1", "--policy", "noftc", "--out", "v1", "--quiet"],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0 and Path("v1", "summary.md").is_file(), res.stderr
    step("Gymnasium's own SyncVectorEnv stacks the info of every id")
    for env_id in scara_fault.ENV_IDS:
        sync = gym.make_vec(env_id, num_envs=3, vectorization_mode="sync", ground_truth=True)
        sync.reset(seed=0)
        for _ in range(5):
            *_, info = sync.step(sync.action_space.sample())
        assert info["alarm_time"].dtype == np.float64 and info["faults"].shape == (3, 4, 5), env_id
        sync.close()
        step("make_vec + Gymnasium vector wrappers")
    from gymnasium.wrappers.vector import NormalizeObservation, RecordEpisodeStatistics

    for env_id in scara_fault.ENV_IDS:
        venv = RecordEpisodeStatistics(NormalizeObservation(gym.make_vec(env_id, num_envs=8)))
        obs, _ = venv.reset(seed=1)
        ended = 0
        for _ in range(600):
            obs, rew, term, trunc, info = venv.step(venv.action_space.sample())
            assert np.all(np.isfinite(obs)), env_id
            ended += int(np.sum(info["_episode"])) if "episode" in info else 0
        assert ended >= 8, (env_id, ended)  # every sub-env finished an episode, with statistics
        venv.close()


def _puffer_env(env_id: str, buf: Any = None, seed: Any = None) -> Any:
    """PufferLib's emulation of ``env_id`` (at module level: the Multiprocessing backend
    pickles its creator for worker processes that start fresh, with the id prefixed)."""
    import gymnasium as gym
    import pufferlib.emulation

    return pufferlib.emulation.GymnasiumPufferEnv(env=gym.make(f"scara_fault:{env_id}"), buf=buf, seed=seed)


def _tianshou(env_id: str) -> None:
    """Tianshou 2's PPO on one id (its DummyVectorEnv, Collector and on-policy trainer):
    Discrete, MultiDiscrete through Tianshou's own ``MultiDiscreteToDiscrete``, or Box
    with unclipped Gaussian samples (no action scaling or bounding: the env clips)."""
    import gymnasium as gym
    import numpy as np
    import torch
    from tianshou.algorithm import PPO
    from tianshou.algorithm.modelfree.reinforce import DiscreteActorPolicy, ProbabilisticActorPolicy
    from tianshou.algorithm.optim import AdamOptimizerFactory
    from tianshou.data import Collector, CollectStats, VectorReplayBuffer
    from tianshou.env import DummyVectorEnv, MultiDiscreteToDiscrete
    from tianshou.trainer import OnPolicyTrainerParams
    from tianshou.utils.net.common import Net
    from tianshou.utils.net.continuous import ContinuousActorProbabilistic, ContinuousCritic
    from tianshou.utils.net.discrete import DiscreteActor, DiscreteCritic
    from torch.distributions import Independent, Normal

    def make() -> gym.Env:
        env = gym.make(env_id, max_episode_steps=100)
        return MultiDiscreteToDiscrete(env) if isinstance(env.action_space, gym.spaces.MultiDiscrete) else env

    env = make()
    shape = env.observation_space.shape
    torch.manual_seed(0)
    policy: Any
    space = env.action_space
    if isinstance(space, gym.spaces.Discrete):
        actor = DiscreteActor(preprocess_net=Net(state_shape=shape, hidden_sizes=[64]), action_shape=int(space.n))
        critic: Any = DiscreteCritic(preprocess_net=Net(state_shape=shape, hidden_sizes=[64]))
        policy = DiscreteActorPolicy(actor=actor, dist_fn=torch.distributions.Categorical, action_space=space)
    else:
        net = Net(state_shape=shape, hidden_sizes=[64])
        cont = ContinuousActorProbabilistic(preprocess_net=net, action_shape=space.shape, unbounded=True)
        critic = ContinuousCritic(preprocess_net=Net(state_shape=shape, hidden_sizes=[64]))
        policy = ProbabilisticActorPolicy(
            actor=cont,
            dist_fn=lambda loc_scale: Independent(Normal(*loc_scale), 1),
            action_space=space,
            action_scaling=False,
            action_bound_method=None,
        )
    algo = PPO(policy=policy, critic=critic, optim=AdamOptimizerFactory(lr=3e-4))
    train_envs = DummyVectorEnv([make for _ in range(4)])
    train_envs.seed(0)
    result = algo.run_training(
        OnPolicyTrainerParams(
            training_collector=Collector[CollectStats](algo, train_envs, VectorReplayBuffer(2048, 4)),
            test_collector=Collector[CollectStats](algo, DummyVectorEnv([make for _ in range(2)])),
            max_epochs=1,
            epoch_num_steps=1600,
            collection_step_num_env_steps=800,
            update_step_num_repetitions=2,
            test_step_num_episodes=2,
            batch_size=256,
            test_in_training=False,
            show_progress=False,
            verbose=False,
        )
    )
    assert np.isfinite(result.best_reward), result
    print(f"    {env_id}: Tianshou PPO ok (1,600 steps; best test return {result.best_reward:.1f})")


def rllib() -> None:
    import gymnasium as gym
    import ray
    from ray.rllib.algorithms.ppo import PPOConfig

    step(f"RLlib PPO on every role, env runners in Ray workers, module-prefixed ids (gymnasium {gym.__version__})")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        for env_id in ("ScaraFault-v0", "ScaraFaultIsolatorMD-v0", "ScaraFaultController-v0"):
            t0 = time.perf_counter()
            config = (
                PPOConfig()
                .environment(f"scara_fault:{env_id}", env_config={"max_episode_steps": 100})
                .env_runners(num_env_runners=1, num_envs_per_env_runner=2)
                .training(train_batch_size_per_learner=400, minibatch_size=100, num_epochs=1)
            )
            algo = config.build_algo()
            result = algo.train()
            algo.stop()
            ret = result["env_runners"]["episode_return_mean"]
            assert result["env_runners"]["num_env_steps_sampled_lifetime"] >= 400 and ret == ret, result["env_runners"]
            print(f"    {env_id}: ok (one iteration, episode return {ret:.1f}, {time.perf_counter() - t0:.1f} s)")
    finally:
        ray.shutdown()


def clients() -> None:
    import gymnasium as gym
    import numpy as np

    import scara_fault

    step("SB3 check_env for every role")
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.env_checker import check_env as sb3_check

    for role in ROLES:
        sb3_check(gym.make("ScaraFault-v0", role=role).unwrapped)
    step("SB3 PPO (supervisor, isolator) and SAC (controller), a few thousand steps each")
    for env_id, algo in (("ScaraFault-v0", PPO), ("ScaraFaultIsolator-v0", PPO), ("ScaraFaultController-v0", SAC)):
        env = gym.make(env_id, max_episode_steps=200)
        kwargs = {"n_steps": 512, "batch_size": 128} if algo is PPO else {"learning_starts": 200}
        model = algo("MlpPolicy", env, seed=0, device="cpu", verbose=0, **kwargs)
        model.learn(2048 if algo is PPO else 1000)
        obs, _ = env.reset(seed=0)
        action, _ = model.predict(obs, deterministic=True)
        env.step(action)
        print(f"    {env_id}: {algo.__name__} ok")
    step("TorchRL GymEnv(id) + check_env_specs for every role, also reading the info")
    from torchrl.envs import GymEnv
    from torchrl.envs.libs.gym import default_info_dict_reader
    from torchrl.envs.utils import check_env_specs

    for env_id in ("ScaraFault-v0", "ScaraFaultIsolator-v0", "ScaraFaultController-v0"):
        env = GymEnv(env_id)
        check_env_specs(env, seed=0)
        td = env.rollout(20)
        assert td.shape[-1] == 20, td.shape
        # Every info entry (ground_truth=True), through TorchRL's own lazy reader (it
        # infers the specs).
        with_info = GymEnv(env_id, ground_truth=True)
        with_info.set_info_dict_reader(default_info_dict_reader())
        check_env_specs(with_info, seed=0)
        td = with_info.rollout(20)
        assert td["next", "alarm_time"].shape[0] == 20 and td["next", "engaged_joints"].shape == (20, 3)
        assert td["next", "faults"].shape == (20, 4, 5)
        n = len(gym.make(env_id, ground_truth=True).reset(seed=0)[1])
        print(f"    {env_id}: ok (all {n} info keys read by TorchRL)")
    step("TorchRL's fast recipe: GymWrapper over the native vector env, autoreset disabled")
    from torchrl.envs import GymWrapper

    for env_id in ("ScaraFault-v0", "ScaraFaultIsolatorMD-v0", "ScaraFaultController-v0"):
        env = GymWrapper(gym.make_vec(env_id, num_envs=64, autoreset_mode="disabled"))
        check_env_specs(env, seed=0)
        t0 = time.perf_counter()
        td = env.rollout(1100, break_when_any_done=False)  # two episode ends per sub-env, reset by TorchRL
        rate = 64 * 1100 / (time.perf_counter() - t0)
        assert td.batch_size == (64, 1100) and int(td["next", "done"].sum()) == 128, td
        print(f"    {env_id}: ok, {rate:,.0f} env steps/s")
    step("skrl: its Gymnasium wrapper over the native vector env, every role, across episode ends")
    import torch
    from skrl.envs.wrappers.torch import wrap_env

    for env_id, shape, sample in (
        ("ScaraFault-v0", (8, 1), lambda: torch.randint(0, 2, (8, 1))),
        ("ScaraFaultIsolatorMD-v0", (8, 1), lambda: torch.randint(0, 2, (8, 3))),
        ("ScaraFaultController-v0", (8, 1), lambda: 3.0 * torch.randn(8, 3)),  # unclipped Gaussian samples
    ):
        env = wrap_env(gym.make_vec(env_id, num_envs=8, max_episode_steps=60), wrapper="gymnasium")
        obs, _ = env.reset()
        ends = 0
        for _ in range(150):
            obs, rew, term, trunc, _ = env.step(sample())
            ends += int((term | trunc).sum())
        assert tuple(rew.shape) == shape and torch.isfinite(obs).all() and ends >= 16, (env_id, ends)
        print(f"    {env_id}: ok ({ends} episode ends)")
    step("PufferLib 3 (pufferlib-core): GymnasiumPufferEnv, Serial and Multiprocessing backends")
    import pufferlib.vector

    # PufferLib's emulation cannot unpack MultiBinary actions (its struct view fails):
    # the isolator goes through its MultiDiscrete id.
    for env_id in ("ScaraFault-v0", "ScaraFaultIsolatorMD-v0", "ScaraFaultController-v0"):
        for backend, kw in ((pufferlib.vector.Serial, {}), (pufferlib.vector.Multiprocessing, {"num_workers": 2})):
            vec = pufferlib.vector.make(functools.partial(_puffer_env, env_id), backend=backend, num_envs=4, **kw)
            obs, _ = vec.reset(seed=0)
            for _ in range(100):
                obs, rew, term, trunc, _ = vec.step(vec.action_space.sample())
            assert obs.shape[0] == 4 and np.isfinite(obs).all() and np.isfinite(rew).all()
            vec.close()
        print(f"    {env_id}: ok")
    step("CleanRL-style PPO: a fresh process with --env-id only, raw Gaussian samples to the controller")
    script = Path(__file__).resolve().parent / "cleanrl_style_ppo.py"
    for env_id in ("scara_fault:ScaraFault-v0", "scara_fault:ScaraFaultController-v0"):
        res = subprocess.run([sys.executable, str(script), "--env-id", env_id], capture_output=True, text=True)
        assert res.returncode == 0 and "cleanrl-style ok" in res.stdout, res.stdout + res.stderr
        print("    " + res.stdout.strip().splitlines()[-1])
    step("Tianshou 2: PPO on every role (the isolator through MultiDiscreteToDiscrete)")
    for env_id in ("ScaraFault-v0", "ScaraFaultIsolatorMD-v0", "ScaraFaultController-v0"):
        _tianshou(env_id)
    step("RecordVideo writes a file")
    from gymnasium.wrappers import RecordVideo

    with tempfile.TemporaryDirectory() as d:
        env = RecordVideo(gym.make("ScaraFault-v0", render_mode="rgb_array", max_episode_steps=50), d)
        env.reset(seed=0)
        done = False
        while not done:
            _, _, term, trunc, _ = env.step(0)
            done = term or trunc
        env.close()
        videos = list(Path(d).glob("*.mp4"))
        assert videos and videos[0].stat().st_size > 1000, videos
    assert np.isfinite(scara_fault.ScaraFaultEnv().reset(seed=0)[0]).all()


if __name__ == "__main__":
    stage, pages = sys.argv[1], [Path(a) for a in sys.argv[2:]]
    {"core": lambda: core(pages), "clients": clients, "rllib": rllib}[stage]()
    step(f"stage {stage}: all checks passed")
