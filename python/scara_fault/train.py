"""``scara-fault train``: a seeded stable-baselines3 recipe for the supervisor roles.

Trains PPO or DQN on the native vector env (through :class:`ScaraFaultSB3VecEnv`)
with observation normalisation, TensorBoard logs and checkpoints, then writes
``model.zip`` (SB3), ``vecnormalize.pkl`` and ``policy.npz`` (the deterministic actor
with the normalisation folded in, runnable without torch by
:class:`scara_fault.mlp.MLPPolicy`). Training seeds are below
``scara_fault.suites.EVAL_SEED_BASE``, so no evaluation episode is trained on.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from scara_fault.suites import EVAL_SEED_BASE

__all__ = ["train"]

ALGOS = ("ppo", "dqn")
REWARDS = ("tracking", "score")
#: ``constant``: 3e-4 throughout; ``linear``: from 3e-4 down to 0 at the end (PPO only).
LR_SCHEDULES = ("constant", "linear")


def train(
    algo: str = "ppo",
    *,
    role: str = "supervisor",
    timesteps: int = 200_000,
    seed: int = 0,
    num_envs: int = 16,
    out: str | Path = "runs/supervisor",
    preset: str = "randomized",
    tensorboard: bool = True,
    checkpoint_every: int = 50_000,
    verbose: int = 0,
    reward: str = "tracking",
    suite: str | None = None,
    history: int = 1,
    lr_schedule: str = "constant",
    **env_kwargs: Any,
) -> Path:
    """Train a supervisor; returns the output folder.

    ``suite`` trains in that benchmark suite's env configuration (``standard``,
    ``hard-v2``, ...; the episodes themselves are never seen: training seeds lie below
    ``EVAL_SEED_BASE``). ``reward="score"`` makes the return the benchmark's episode
    score (``reward_mode="score"``) and draws healthy and faulty episodes 50/50, the
    score's weighting (``healthy_prob`` in ``env_kwargs`` overrides that)."""
    if lr_schedule not in LR_SCHEDULES:
        raise ValueError(f"lr_schedule = {lr_schedule!r}: expected one of {list(LR_SCHEDULES)}")
    if reward not in REWARDS:
        raise ValueError(f"reward = {reward!r}: expected one of {list(REWARDS)}")
    if suite is not None:
        from scara_fault.suites import get_suite

        env_kwargs = {**get_suite(suite).env_kwargs, **env_kwargs}
        preset = env_kwargs.pop("preset", preset)
    if reward == "score":
        env_kwargs = {"healthy_prob": 0.5, **env_kwargs, "reward_mode": "score"}
    if algo not in ALGOS:
        raise ValueError(f"algo = {algo!r}: expected one of {list(ALGOS)}")
    if role not in ("supervisor", "isolator"):
        raise ValueError(f"role = {role!r}: the recipe trains 'supervisor' or 'isolator' agents")
    if algo == "dqn" and role == "isolator":
        raise ValueError("DQN needs a Discrete action space: use role='supervisor' or algo='ppo'")
    if not isinstance(timesteps, int) or timesteps < 1:
        raise ValueError(f"timesteps = {timesteps!r} must be a positive int")
    if not 0 <= seed < EVAL_SEED_BASE - num_envs:
        raise ValueError(f"seed = {seed} is out of range: training seeds must lie in [0, {EVAL_SEED_BASE - num_envs})")
    try:
        import stable_baselines3 as sb3
        from stable_baselines3.common.callbacks import CheckpointCallback
        from stable_baselines3.common.vec_env import VecMonitor, VecNormalize
    except ImportError as exc:
        raise ImportError("training needs stable-baselines3 and torch: pip install 'scara-fault[train]'") from exc

    from scara_fault.sb3 import ScaraFaultSB3VecEnv

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    raw = ScaraFaultSB3VecEnv(num_envs, role=role, preset=preset, history=history, **env_kwargs)
    raw.seed(seed)
    venv = VecNormalize(VecMonitor(raw), norm_obs=True, norm_reward=True, clip_obs=10.0)
    tb = str(out / "tb") if tensorboard else None
    model: Any
    if algo == "ppo":
        model = sb3.PPO(
            "MlpPolicy",
            venv,
            seed=seed,
            n_steps=256,
            batch_size=256,
            learning_rate=(lambda progress: 3e-4 * progress) if lr_schedule == "linear" else 3e-4,
            gamma=0.99,
            ent_coef=0.01,
            tensorboard_log=tb,
            verbose=verbose,
            device="cpu",
        )
    else:
        model = sb3.DQN(
            "MlpPolicy",
            venv,
            seed=seed,
            learning_starts=1000,
            buffer_size=100_000,
            exploration_fraction=0.3,
            target_update_interval=2000,
            tensorboard_log=tb,
            verbose=verbose,
            device="cpu",
        )
    ckpt = CheckpointCallback(
        save_freq=max(checkpoint_every // num_envs, 1),
        save_path=str(out / "checkpoints"),
        name_prefix=algo,
        save_vecnormalize=True,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=timesteps, callback=ckpt, progress_bar=False)
    seconds = time.perf_counter() - t0
    model.save(out / "model.zip")
    venv.save(str(out / "vecnormalize.pkl"))
    _export_normalised(model, venv, out / "policy.npz", role, history)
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
        "lr_schedule": lr_schedule,
        "env_kwargs": env_kwargs,
        "train_seconds": round(seconds, 1),
    }
    (out / "train.json").write_text(json.dumps(meta, indent=2) + "\n")
    venv.close()
    return out


def _export_normalised(model: Any, venv: Any, path: Path, role: str, history: int = 1) -> None:
    """Fold VecNormalize's observation scaling (clipping aside) into the first layer."""
    from scara_fault.mlp import MLPPolicy, export_sb3

    export_sb3(model, path, role)
    pol = MLPPolicy.load(path)
    mean = venv.obs_rms.mean.astype(np.float64)
    std = np.sqrt(venv.obs_rms.var.astype(np.float64) + venv.epsilon)
    arrays: dict[str, Any] = {f"w{i}": w for i, w in enumerate(pol.weights)}
    arrays |= {f"b{i}": b for i, b in enumerate(pol.biases)}
    arrays.update(
        layers=np.int64(len(pol.weights)),
        activation=np.str_(pol.activation),
        role=np.str_(role),
        obs_mean=mean,
        obs_std=std,
        obs_clip=np.float64(venv.clip_obs),
        history=np.int64(history),
    )
    np.savez(path, **arrays)
