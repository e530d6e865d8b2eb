"""A CleanRL-style PPO (after CleanRL's ``ppo_continuous_action.py``), run by
``make wheel-check`` as a user would run one: a fresh process that knows the env only
by ``--env-id`` (it never imports ``scara_fault``), Gymnasium's ``SyncVectorEnv`` of
``gym.make`` thunks with CleanRL's statistics and normalisation wrappers, and the
policy's raw Gaussian samples sent to the env (no ``ClipAction``: the env clips them,
as MuJoCo clamps a control). Discrete action spaces get a categorical head.

    python scripts/cleanrl_style_ppo.py --env-id scara_fault:ScaraFaultController-v0
"""

from __future__ import annotations

import argparse
import sys

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.distributions import Categorical, Normal


def make_env(env_id: str, max_episode_steps: int):  # noqa: ANN201 - CleanRL's thunk
    def thunk() -> gym.Env:
        env = gym.make(env_id, max_episode_steps=max_episode_steps)
        env = gym.wrappers.RecordEpisodeStatistics(env)
        return gym.wrappers.NormalizeObservation(env)

    return thunk


class Agent(nn.Module):
    def __init__(self, envs: gym.vector.VectorEnv) -> None:
        super().__init__()
        n_obs = int(np.prod(envs.single_observation_space.shape))
        space = envs.single_action_space
        self.discrete = isinstance(space, gym.spaces.Discrete)
        n_out = int(space.n) if self.discrete else int(np.prod(space.shape))
        self.critic = nn.Sequential(nn.Linear(n_obs, 64), nn.Tanh(), nn.Linear(64, 1))
        self.actor = nn.Sequential(nn.Linear(n_obs, 64), nn.Tanh(), nn.Linear(64, n_out))
        self.logstd = nn.Parameter(torch.zeros(1, n_out))

    def dist(self, x: torch.Tensor) -> torch.distributions.Distribution:
        out = self.actor(x)
        return Categorical(logits=out) if self.discrete else Normal(out, self.logstd.exp().expand_as(out))

    def act(self, x: torch.Tensor, action: torch.Tensor | None = None):  # noqa: ANN201
        d = self.dist(x)
        if action is None:
            action = d.sample()
        logp = d.log_prob(action)
        ent = d.entropy()
        if not self.discrete:
            logp, ent = logp.sum(1), ent.sum(1)
        return action, logp, ent, self.critic(x).squeeze(-1)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--env-id", required=True)
    p.add_argument("--num-envs", type=int, default=4)
    p.add_argument("--num-steps", type=int, default=128)
    p.add_argument("--total-timesteps", type=int, default=2048)
    p.add_argument("--max-episode-steps", type=int, default=100)
    p.add_argument("--seed", type=int, default=1)
    a = p.parse_args()
    assert "scara_fault" not in sys.modules  # the id alone brings the package in
    torch.manual_seed(a.seed)
    envs = gym.vector.SyncVectorEnv([make_env(a.env_id, a.max_episode_steps) for _ in range(a.num_envs)])
    agent = Agent(envs)
    opt = torch.optim.Adam(agent.parameters(), lr=3e-4, eps=1e-5)
    obs, _ = envs.reset(seed=a.seed)
    nxt = torch.tensor(obs, dtype=torch.float32)
    outside = episodes = 0
    for _ in range(a.total_timesteps // (a.num_envs * a.num_steps)):
        buf = {k: [] for k in ("obs", "act", "logp", "val", "rew", "done")}
        for _ in range(a.num_steps):
            with torch.no_grad():
                action, logp, _, val = agent.act(nxt)
            sent = action.numpy()
            if not agent.discrete:
                outside += int((np.abs(sent) > 1).any(axis=1).sum())
            obs, rew, term, trunc, info = envs.step(sent)
            assert np.isfinite(obs).all() and np.isfinite(rew).all()
            episodes += int(np.sum(info.get("_episode", 0)))
            for k, v in (("obs", nxt), ("act", action), ("logp", logp), ("val", val)):
                buf[k].append(v)
            buf["rew"].append(torch.tensor(rew, dtype=torch.float32))
            buf["done"].append(torch.tensor(term | trunc, dtype=torch.float32))
            nxt = torch.tensor(obs, dtype=torch.float32)
        t = {k: torch.stack(v) for k, v in buf.items()}
        with torch.no_grad():
            last = agent.act(nxt)[3]
        adv = torch.zeros_like(t["rew"])
        gae = torch.zeros(a.num_envs)
        for i in reversed(range(a.num_steps)):
            nv = last if i == a.num_steps - 1 else t["val"][i + 1]
            delta = t["rew"][i] + 0.99 * nv * (1 - t["done"][i]) - t["val"][i]
            gae = delta + 0.99 * 0.95 * (1 - t["done"][i]) * gae
            adv[i] = gae
        ret = adv + t["val"]
        flat_obs = t["obs"].reshape(-1, t["obs"].shape[-1])
        flat_act = t["act"].reshape((-1,) + t["act"].shape[2:])
        for _ in range(4):
            _, logp, ent, val = agent.act(flat_obs, flat_act)
            ratio = (logp - t["logp"].reshape(-1)).exp()
            a_n = adv.reshape(-1)
            a_n = (a_n - a_n.mean()) / (a_n.std() + 1e-8)
            pg = torch.max(-a_n * ratio, -a_n * ratio.clamp(0.8, 1.2)).mean()
            loss = pg + 0.5 * ((val - ret.reshape(-1)) ** 2).mean() - 0.01 * ent.mean()
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
            opt.step()
    envs.close()
    assert episodes >= a.num_envs, episodes
    if not agent.discrete:
        assert outside > 0, "no sample left the action box: the clipping path was not exercised"
    print(f"cleanrl-style ok: {a.env_id}, {episodes} episodes, {outside} steps with an action outside the box")


if __name__ == "__main__":
    main()
