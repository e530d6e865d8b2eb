"""``scara-fault train``: seeded stable-baselines3 recipes for the three roles.

Trains on the native vector env (through :class:`ScaraFaultSB3VecEnv`) with
observation normalisation, TensorBoard logs and checkpoints, then writes ``model.zip``
(SB3), ``vecnormalize.pkl`` and ``policy.npz`` (the deterministic actor with the
normalisation folded in, runnable without torch by :func:`scara_fault.mlp.load_npz`).
Training seeds are below ``scara_fault.suites.EVAL_SEED_BASE``, so no evaluation
episode is trained on.

Which algorithm drives which role (``ALGO_ROLES``): PPO any role; sb3-contrib's
RecurrentPPO (``recurrent-ppo``, an LSTM policy: memory without ``history``) any role;
DQN the supervisor (``Discrete``); SAC and TD3 the controller (``Box``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from scara_fault.layout import SUPERVISING_ROLES, check_observation
from scara_fault.policies import check_prior
from scara_fault.study import kernel_build
from scara_fault.suites import EVAL_SEED_BASE

__all__ = ["ALGOS", "ALGO_ROLES", "ENGAGE_BIAS", "RECIPES", "train"]

#: The roles each algorithm can train (by the role's action space).
ALGO_ROLES: dict[str, tuple[str, ...]] = {
    "ppo": ("supervisor", "isolator", "controller"),
    "recurrent-ppo": ("supervisor", "isolator", "controller"),
    "dqn": ("supervisor",),
    "sac": ("controller",),
    "td3": ("controller",),
}
ALGOS = tuple(ALGO_ROLES)
REWARDS = ("tracking", "score", "isolation_score")
#: ``constant``: 3e-4 throughout; ``linear``: from 3e-4 down to 0 at the end (PPO only).
LR_SCHEDULES = ("constant", "linear")
#: The initial engage logit of PPO supervisors and isolators (:func:`train`).
ENGAGE_BIAS = -5.0
#: PPO hyperparameters per recipe; ``num_envs`` is the recipe's sub-env count.
RECIPES: dict[str, dict[str, int]] = {
    "default": {"num_envs": 16, "n_steps": 256, "batch_size": 256, "n_epochs": 10},
    "fast": {"num_envs": 256, "n_steps": 64, "batch_size": 4096, "n_epochs": 4},
}


def _version() -> str:
    from scara_fault import __version__

    return __version__


def train(
    algo: str = "ppo",
    *,
    role: str = "supervisor",
    timesteps: int = 200_000,
    seed: int = 0,
    num_envs: int | None = None,
    out: str | Path = "runs/supervisor",
    preset: str = "randomized",
    tensorboard: bool = True,
    checkpoint_every: int = 50_000,
    verbose: int = 0,
    reward: str = "tracking",
    suite: str | None = None,
    history: int = 1,
    lr_schedule: str = "constant",
    prior: str | None = None,
    initial_action_bias: float | None = None,
    recipe: str = "default",
    torch_threads: int | None = 1,
    initial_log_std: float | None = None,
    observation: str = "diagnostic",
    isolator_action: str = "multi_binary",
    **env_kwargs: Any,
) -> Path:
    """Train an agent for ``role`` with ``algo`` (see ``ALGO_ROLES``); returns the output folder.

    ``suite`` trains in that benchmark suite's env configuration (``standard``,
    ``hard-v2``, ...; the episodes themselves are never seen: training seeds lie below
    ``EVAL_SEED_BASE``). ``reward="score"`` makes the return the benchmark's episode
    score (``reward_mode="score"``) and draws healthy and faulty episodes 50/50, the
    score's weighting (``healthy_prob`` in ``env_kwargs`` overrides that); the
    controller's objective is the tracking reward, so it trains with ``"tracking"`` only.
    ``prior="analytic"`` trains a residual on the analytic FTC: a supervisor's env
    engages when the analytic FTC or the agent does (:class:`scara_fault.AnalyticOr`);
    a controller's correction is eq. 17's plus the agent's output times
    :data:`scara_fault.policies.RESIDUAL_SCALE`, the latter only while the adaptive
    laws run (:class:`scara_fault.AnalyticPlus`: SB3's initial mean output is near 0,
    so training starts at the analytic FTC). The files record the prior, so the
    benchmark runs the same combination.
    ``initial_action_bias`` (supervisor and isolator, PPO/RecurrentPPO) starts the
    engage logit (the supervisor's; each joint's for the isolator) at that value;
    ``None`` (default): :data:`ENGAGE_BIAS` (-5, engage with probability 0.7 % per step)
    for those roles, nothing for the controller. At 0 (the library's own
    initialisation) the policy engages with probability 1/2 per step, so in the first
    steps of every training episode, and the healthy return ("never engage") is never
    seen: such runs collapse to "always engage".
    ``initial_log_std`` (controller, PPO/RecurrentPPO) starts the Gaussian policy's log
    standard deviation at that value instead of SB3's 0 (a standard deviation of 1 on
    ``[-1, 1]`` actions); ``None`` leaves it.
    ``observation="measurements"`` trains on the measurements, the reference and the
    commanded torque only ("RL alone": no residual, threshold or diagnosis; no prior,
    which reads them); the files record it, so the benchmark and studies build that
    observation for the policy.
    ``isolator_action="joint_set"`` (isolator, PPO/RecurrentPPO) trains on ``Discrete(8)``:
    *when* and *which* in one categorical (0: name no joint; ``k``: the joints of
    :data:`scara_fault.env.JOINT_SETS` row ``k``), its engage logits started so that
    some set is named with the supervisor's probability per step; the exports give the
    mask, so the benchmark runs them in the default action space.
    ``reward="isolation_score"`` (isolator) makes the return the benchmark's
    isolation-aware score: a detection pays only with exactly the faulty joints named.

    ``recipe`` picks the PPO hyperparameters (:data:`RECIPES`) and, unless
    ``num_envs`` is given, the sub-env count: ``"default"`` (16 sub-envs, 256 steps per
    update, minibatches of 256, 10 epochs) or ``"fast"`` (256 sub-envs, 64 steps, minibatches of 4096, 4 epochs: the
    throughput the batched kernel allows; ``make bench-train`` measures both).
    ``torch_threads`` sets torch's intra-op threads for this process (1 by default: more
    threads fight the kernel's on a small machine; ``None`` leaves torch's setting)."""
    if lr_schedule not in LR_SCHEDULES:
        raise ValueError(f"lr_schedule = {lr_schedule!r}: expected one of {list(LR_SCHEDULES)}")
    if reward not in REWARDS:
        raise ValueError(f"reward = {reward!r}: expected one of {list(REWARDS)}")
    if suite is not None:
        from scara_fault.suites import get_suite

        env_kwargs = {**get_suite(suite).env_kwargs, **env_kwargs}
        preset = env_kwargs.pop("preset", preset)
    if algo not in ALGOS:
        raise ValueError(f"algo = {algo!r}: expected one of {list(ALGOS)}")
    if role not in ALGO_ROLES["ppo"]:
        raise ValueError(f"role = {role!r}: expected one of {list(ALGO_ROLES['ppo'])}")
    if role not in ALGO_ROLES[algo]:
        from scara_fault.layout import action_space_spec

        kind = action_space_spec(role)["kind"]
        raise ValueError(
            f"algo = {algo!r} cannot train the {role!r} role ({kind} actions): {algo!r} trains "
            f"{list(ALGO_ROLES[algo])}; every role: 'ppo' or 'recurrent-ppo'"
        )
    check_prior(prior, role)
    observation = check_observation(observation)
    if prior is not None and observation != "diagnostic":
        raise ValueError(
            f"prior = {prior!r} reads the observer's residuals (observation='diagnostic'); "
            f"observation = {observation!r} has none: train it without a prior"
        )
    if recipe not in RECIPES:
        raise ValueError(f"recipe = {recipe!r}: expected one of {list(RECIPES)}")
    hyper = RECIPES[recipe]
    if num_envs is None:
        num_envs = hyper["num_envs"]
    if recipe == "fast" and algo not in ("ppo", "recurrent-ppo"):
        raise ValueError(f"recipe = 'fast' is a PPO recipe; algo = {algo!r} takes 'default'")
    if torch_threads is not None and (
        isinstance(torch_threads, bool) or not isinstance(torch_threads, int) or not 1 <= torch_threads <= 256
    ):
        raise ValueError(f"torch_threads = {torch_threads!r}: expected None or an int in [1, 256]")
    engages = role in SUPERVISING_ROLES and algo in ("ppo", "recurrent-ppo")
    if initial_action_bias is None and engages:
        initial_action_bias = ENGAGE_BIAS  # the default applies where there is an engage logit
    if initial_action_bias is not None:
        if not engages:
            raise ValueError(
                "initial_action_bias sets the engage logits of a PPO/RecurrentPPO supervisor or isolator; "
                f"got role = {role!r}, algo = {algo!r}"
            )
        if not _is_number(initial_action_bias) or not np.isfinite(initial_action_bias) or abs(initial_action_bias) > 20:
            raise ValueError(f"initial_action_bias = {initial_action_bias!r}: expected a finite value in [-20, 20]")
    if initial_log_std is not None:
        if role != "controller" or algo not in ("ppo", "recurrent-ppo"):
            raise ValueError(
                "initial_log_std sets the Gaussian policy of a PPO/RecurrentPPO controller; "
                f"got role = {role!r}, algo = {algo!r}"
            )
        if not _is_number(initial_log_std) or not np.isfinite(initial_log_std) or not -10.0 <= initial_log_std <= 2.0:
            raise ValueError(f"initial_log_std = {initial_log_std!r}: expected a finite value in [-10, 2]")
    if reward == "score" and role == "controller":
        raise ValueError("reward = 'score' scores supervisors; the controller role trains on reward='tracking'")
    if reward == "isolation_score" and role != "isolator":
        raise ValueError(f"reward = 'isolation_score' scores the joints an isolator names, not the {role!r} role")
    from scara_fault.env import check_isolator_action

    isolator_action = check_isolator_action(isolator_action, role)
    if isolator_action == "joint_set" and algo not in ("ppo", "recurrent-ppo"):
        raise ValueError(f"isolator_action = 'joint_set' trains with 'ppo' or 'recurrent-ppo', not {algo!r}")
    if lr_schedule == "linear" and algo not in ("ppo", "recurrent-ppo"):
        raise ValueError(f"lr_schedule = 'linear' is a PPO recipe; algo = {algo!r} takes 'constant'")
    if reward in ("score", "isolation_score"):
        env_kwargs = {"healthy_prob": 0.5, **env_kwargs, "reward_mode": reward}
    if not isinstance(timesteps, int) or timesteps < 1:
        raise ValueError(f"timesteps = {timesteps!r} must be a positive int")
    if not 0 <= seed < EVAL_SEED_BASE - num_envs:
        raise ValueError(f"seed = {seed} is out of range: training seeds must lie in [0, {EVAL_SEED_BASE - num_envs})")
    try:
        from stable_baselines3.common.callbacks import CheckpointCallback
        from stable_baselines3.common.vec_env import VecMonitor, VecNormalize
    except ImportError as exc:
        raise ImportError("training needs stable-baselines3 and torch: pip install 'scara-fault[train]'") from exc

    from scara_fault.mlp import export_sb3
    from scara_fault.sb3 import ScaraFaultSB3VecEnv

    if torch_threads is not None:
        import torch

        torch.set_num_threads(torch_threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    raw = ScaraFaultSB3VecEnv(
        num_envs,
        role=role,
        preset=preset,
        history=history,
        observation=observation,
        **({"isolator_action": isolator_action} if role == "isolator" else {}),
        **env_kwargs,
    )
    raw.seed(seed)
    if prior is not None:
        raw = _on_prior(raw, prior, role, env_kwargs.get("action_scale"))
    venv = VecNormalize(VecMonitor(raw), norm_obs=True, norm_reward=True, clip_obs=10.0)
    tb = str(out / "tb") if tensorboard else None
    model = _model(algo, venv, seed, tb, verbose, lr_schedule, hyper)
    if initial_action_bias is not None:
        _set_engage_bias(model, role, float(initial_action_bias))
    if initial_log_std is not None:
        import torch

        with torch.no_grad():
            model.policy.log_std.fill_(float(initial_log_std))
    ckpt = CheckpointCallback(
        save_freq=max(checkpoint_every // num_envs, 1),
        save_path=str(out / "checkpoints"),
        name_prefix=algo,
        save_vecnormalize=True,
    )
    # The build that runs: read now, not after training (a rebuild meanwhile replaces
    # the file on disk, not the module this process loaded).
    build = kernel_build()
    t0 = time.perf_counter()
    model.learn(total_timesteps=timesteps, callback=ckpt, progress_bar=False)
    seconds = time.perf_counter() - t0
    model.save(out / "model.zip")
    venv.save(str(out / "vecnormalize.pkl"))
    export_sb3(model, out / "policy.npz", role, norm=venv, extra=export_record(history, prior, observation))
    ppo_hyper = {k: v for k, v in hyper.items() if k != "num_envs"} if algo in ("ppo", "recurrent-ppo") else {}
    if algo == "recurrent-ppo":  # what _model gives it: sequences need larger minibatches
        ppo_hyper["batch_size"] = max(1024, hyper["batch_size"])
    meta = {
        "algo": algo,
        "role": role,
        "timesteps": timesteps,
        "seed": seed,
        "num_envs": num_envs,
        "preset": preset,
        "reward": reward,
        "suite": suite,
        "history": history,
        "observation": observation,
        "isolator_action": isolator_action,
        "lr_schedule": lr_schedule,
        "prior": prior,
        "initial_action_bias": initial_action_bias,
        "initial_log_std": initial_log_std,
        "recipe": recipe,
        "hyperparameters": ppo_hyper,
        "torch_threads": torch_threads,
        "env_kwargs": env_kwargs,
        "train_seconds": round(seconds, 1),
        # What trained it: the package and the kernel build (the native module's sha256).
        "scara_fault_version": _version(),
        "kernel_build": build,
    }
    (out / "train.json").write_text(json.dumps(meta, indent=2) + "\n")
    venv.close()
    return out


def export_record(history: int, prior: str | None, observation: str = "diagnostic") -> dict[str, Any]:
    """What a ``policy.npz`` records of how its policy observes and acts (read back by
    :mod:`scara_fault.registry`): ``history``, and ``prior`` and ``observation`` when
    they are not the defaults (None, ``"diagnostic"``)."""
    return (
        {"history": np.int64(history)}
        | ({"prior": np.str_(prior)} if prior else {})
        | ({"observation": np.str_(observation)} if observation != "diagnostic" else {})
    )


def _is_number(x: Any) -> bool:
    """A real number (an int or float, NumPy's included), not a bool."""
    return isinstance(x, int | float | np.integer | np.floating) and not isinstance(x, bool | np.bool_)


def _set_engage_bias(model: Any, role: str, bias: float) -> None:
    """Start the engage logits at ``bias``: the supervisor's ``Discrete(2)`` head as
    logits ``[0, bias]`` (engage = action 1), the isolator's ``MultiBinary(3)`` head as
    ``bias`` per joint (a Bernoulli logit each), its ``MultiDiscrete([2, 2, 2])`` variant
    as ``[0, bias]`` per joint, its ``Discrete(8)`` (``joint_set``) variant as 0 for "none"
    and ``bias - ln 7`` for each of the 7 sets (some set with the supervisor's
    probability ``e^bias / (1 + e^bias)`` per step)."""
    import torch

    from scara_fault.env import JOINT_SETS

    b = model.policy.action_net.bias
    sets = len(JOINT_SETS)
    with torch.no_grad():
        if b.numel() == 3:  # MultiBinary: one Bernoulli logit per joint
            b.fill_(bias)
        elif b.numel() == sets:  # joint_set: (none, the 7 sets) at the supervisor's engage rate
            b.fill_(bias - float(np.log(sets - 1.0)))
            b[0] = 0.0
        else:  # categorical heads of two: (never, engage) per head
            b.zero_()
            b[1::2] = bias


def _model(algo: str, venv: Any, seed: int, tb: str | None, verbose: int, lr_schedule: str, hyper: dict) -> Any:
    """The algorithm with the recipe's hyperparameters (``hyper``: PPO's)."""
    import stable_baselines3 as sb3

    common: dict[str, Any] = {"seed": seed, "tensorboard_log": tb, "verbose": verbose, "device": "cpu"}
    lr: Any = (lambda progress: 3e-4 * progress) if lr_schedule == "linear" else 3e-4
    if algo == "ppo":
        return sb3.PPO(
            "MlpPolicy",
            venv,
            n_steps=hyper["n_steps"],
            batch_size=hyper["batch_size"],
            n_epochs=hyper["n_epochs"],
            learning_rate=lr,
            gamma=0.99,
            ent_coef=0.01,
            **common,
        )
    if algo == "recurrent-ppo":
        try:
            from sb3_contrib import RecurrentPPO
        except ImportError as exc:
            raise ImportError("algo = 'recurrent-ppo' needs sb3-contrib: pip install 'scara-fault[train]'") from exc
        # One LSTM (64 units) for the actor, another for the critic; sequences of 256 steps.
        model = RecurrentPPO(
            "MlpLstmPolicy",
            venv,
            n_steps=hyper["n_steps"],
            batch_size=max(1024, hyper["batch_size"]),
            n_epochs=hyper["n_epochs"],
            learning_rate=lr,
            gamma=0.99,
            ent_coef=0.01,
            policy_kwargs={"lstm_hidden_size": 64, "net_arch": [64]},
            **common,
        )
        _float_actions(model.rollout_buffer)
        return model
    if algo == "dqn":
        return sb3.DQN(
            "MlpPolicy",
            venv,
            learning_starts=1000,
            buffer_size=100_000,
            exploration_fraction=0.3,
            target_update_interval=2000,
            **common,
        )
    # SAC / TD3 for the controller: 128x128 actor and critics, two gradient steps per
    # vector step (16 env steps), so that 1M env steps train in well under an hour.
    off: dict[str, Any] = {
        "learning_starts": 5000,
        "buffer_size": 300_000,
        "batch_size": 256,
        "train_freq": 1,
        "gradient_steps": 2,
        "policy_kwargs": {"net_arch": [128, 128]},
    }
    if algo == "sac":
        return sb3.SAC("MlpPolicy", venv, learning_rate=3e-4, **off, **common)
    from stable_baselines3.common.noise import NormalActionNoise

    dim = venv.action_space.shape[0]
    noise = NormalActionNoise(np.zeros(dim), 0.1 * np.ones(dim))
    return sb3.TD3("MlpPolicy", venv, learning_rate=1e-3, action_noise=noise, **off, **common)


def _float_actions(buffer: Any) -> None:
    """Hand the PPO loss float actions, as SB3's own rollout buffer does (it casts to
    float32 in ``_get_samples``); sb3-contrib 2.9's recurrent buffer passes the action
    space's dtype through, and torch's Bernoulli log-prob fails on the isolator's int8
    ``MultiBinary`` actions ("result type Float can't be cast to ... Char")."""
    get = buffer._get_samples

    def _get_samples(*args: Any, **kwargs: Any) -> Any:
        samples = get(*args, **kwargs)
        return samples._replace(actions=samples.actions.float())

    buffer._get_samples = _get_samples


def _on_prior(venv: Any, prior: str, role: str, action_scale: Any = None) -> Any:
    """``venv`` whose executed action is the agent's combined with the analytic FTC's
    on the raw observation (:func:`scara_fault.policies.with_prior`'s ``combine``: the
    supervisor's OR, the controller's eq. 17 plus a residual); the class is built here
    since stable-baselines3 is an optional dependency."""
    from stable_baselines3.common.vec_env import VecEnvWrapper

    from scara_fault.policies import with_prior

    combined = with_prior(None, prior, role, action_scale=action_scale)

    class OnPrior(VecEnvWrapper):
        def __init__(self, venv: Any) -> None:
            super().__init__(venv)
            self.obs: Any = None

        def reset(self) -> Any:
            self.obs = self.venv.reset()
            return self.obs

        def step_async(self, actions: Any) -> None:
            self.venv.step_async(combined.combine(self.obs, actions))

        def step_wait(self) -> Any:
            obs, rew, dones, infos = self.venv.step_wait()
            self.obs = obs
            return obs, rew, dones, infos

    return OnPrior(venv)
