"""Fingerprint what a refactor must not change, and time the Python step paths.

``python scripts/fingerprint.py`` prints one short hash per item: every benchmark suite
(episodes and env kwargs), the first 300 episode draws of each packaged study spec, and
500-step rollouts of the single env (observation, reward and every info value) and of an
8-env vector env (observation, reward, flags, ground truth) per role. Run it before and
after a change (``PYTHONPATH`` pointing at the other build) and ``diff`` the outputs.
``--speed`` adds microseconds per step of ``env.step`` per role and of the vector env
(one thread, N = 16 and 1024), best of three runs.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from typing import Any

import gymnasium as gym
import numpy as np

import scara_fault  # noqa: F401  (registers the ids)
from scara_fault import study
from scara_fault.suites import SUITE_IDS, get_suite


def _action(role: str, t: int) -> Any:
    if role == "supervisor":
        return int(t > 100)
    if role == "isolator":
        return np.array([t > 100, 0, t > 200])
    return np.array([0.1, -0.2, 0.05]) * np.sin(t / 10)


def fingerprints() -> dict[str, str]:
    out: dict[str, str] = {}
    for sid in SUITE_IDS:
        s = get_suite(sid)
        blob = json.dumps([(e.seed, e.faults, s.env_kwargs) for e in s.episodes], sort_keys=True, default=str)
        out[sid] = hashlib.sha256(blob.encode()).hexdigest()[:12]
    for name, path in sorted(study.packaged_specs().items()):
        spec = study.load_spec(path)
        blob = json.dumps([study.sample_episode(spec, i) for i in range(300)], sort_keys=True, default=str)
        out["study_" + name] = hashlib.sha256(blob.encode()).hexdigest()[:12]
    for role in ("supervisor", "isolator", "controller"):
        env = gym.make("ScaraFault-v0", role=role, ground_truth=True)
        obs, _ = env.reset(seed=5)
        h = hashlib.sha256(obs.tobytes())
        for t in range(500):
            obs, r, _, _, info = env.step(_action(role, t))
            h.update(obs.tobytes() + np.float64(r).tobytes())
            for k in sorted(info):
                h.update(k.encode() + np.asarray(info[k]).astype(np.float64).tobytes())
        out[role] = h.hexdigest()[:12]
        venv = gym.make_vec("ScaraFault-v0", num_envs=8, role=role, ground_truth=True)
        obs, _ = venv.reset(seed=5)
        h = hashlib.sha256(obs.tobytes())
        for t in range(600):
            a = _action(role, t)
            obs, r, term, trunc, info = venv.step(np.stack([a] * 8) if np.ndim(a) else np.full(8, a))
            h.update(obs.tobytes() + r.tobytes() + term.tobytes() + trunc.tobytes())
            for k in sorted(info):
                if not k.startswith("_"):
                    h.update(k.encode() + np.asarray(info[k]).astype(np.float64).tobytes())
        out[role + "_vec"] = h.hexdigest()[:12]
    return out


def speed() -> dict[str, float]:
    best: dict[str, float] = {}
    for _ in range(3):
        for role in ("supervisor", "isolator", "controller"):
            env = gym.make("ScaraFault-v0", role=role).unwrapped
            env.reset(seed=0)
            a = env.action_space.sample() * 0
            n = 10_000
            t0 = time.perf_counter()
            for i in range(n):
                env.step(a)
                if i % 500 == 499:
                    env.reset()
            us = (time.perf_counter() - t0) / n * 1e6
            best[f"step_{role}_us"] = min(best.get(f"step_{role}_us", np.inf), us)
        for n_envs in (16, 1024):
            venv = gym.make_vec("ScaraFault-v0", num_envs=n_envs, num_threads=1)
            venv.reset(seed=0)
            a = np.zeros(n_envs, np.int64)
            k = max(20, 20_000 // n_envs)
            t0 = time.perf_counter()
            for _ in range(k):
                venv.step(a)
            us = (time.perf_counter() - t0) / (k * n_envs) * 1e6
            best[f"vector_{n_envs}_us_per_env_step"] = min(best.get(f"vector_{n_envs}_us_per_env_step", np.inf), us)
    return {k: round(v, 2) for k, v in best.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--speed", action="store_true", help="also time the step paths")
    args = p.parse_args()
    out: dict[str, Any] = dict(fingerprints())
    if args.speed:
        out.update(speed())
    print(json.dumps(out, indent=1, sort_keys=True))


if __name__ == "__main__":
    main()
