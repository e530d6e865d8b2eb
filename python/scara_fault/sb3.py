"""A stable-baselines3 ``VecEnv`` over the native vector env, so that SB3 trains on
the batched kernel. Needs the ``train`` extra (stable-baselines3, torch)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from scara_fault.vector import ScaraFaultVectorEnv

__all__ = ["ScaraFaultSB3VecEnv"]


class ScaraFaultSB3VecEnv(VecEnv):
    """SB3 semantics on :class:`ScaraFaultVectorEnv`: automatic reset in the ending
    step, ``infos[i]["terminal_observation"]`` and ``"TimeLimit.truncated"``.

    Every ``infos[i]`` holds the step's reward terms (``reward_tracking``,
    ``reward_false_alarm``, ``reward_delay``, ``reward_control``); with
    ``ground_truth=True`` also the ground truth of the vector env's info (the same keys
    and values as the single env's info; NumPy scalars and arrays). ``VecEnv.seed(s)``
    seeds sub-env ``i`` with ``s + i`` at the next ``reset()``; keyword arguments go to
    ``ScaraFaultVectorEnv``.
    """

    def __init__(self, num_envs: int = 8, **kwargs: Any) -> None:
        kwargs = {**kwargs, "autoreset_mode": "same_step", "copy": True}
        self.venv = ScaraFaultVectorEnv(num_envs=num_envs, **kwargs)
        super().__init__(num_envs, self.venv.single_observation_space, self.venv.single_action_space)
        self._actions: np.ndarray | None = None

    def reset(self) -> np.ndarray:
        seeds = [s for s in self._seeds if s is not None] if self._seeds else []
        seed = int(seeds[0]) if seeds else None
        options = self._options[0] if self._options and self._options[0] else None
        obs, _ = self.venv.reset(seed=seed, options=options)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        if self._actions is None:
            raise RuntimeError("step_wait called before step_async")
        obs, rew, term, trunc, info = self.venv.step(self._actions)
        dones = term | trunc
        keys = [k for k in info if not k.startswith("_") and k not in ("final_obs", "final_info")]
        infos: list[dict[str, Any]] = [{k: info[k][i] for k in keys} for i in range(self.num_envs)]
        if dones.any():
            final = info.get("final_obs")
            for i in np.flatnonzero(dones):
                infos[i]["terminal_observation"] = final[i] if final is not None else obs[i]
                infos[i]["TimeLimit.truncated"] = bool(trunc[i] and not term[i])
        return obs, rew.astype(np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [getattr(self.venv, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *args: Any, indices: Any = None, **kwargs: Any) -> list[Any]:
        raise NotImplementedError("the native vector env has no per-sub-env Python objects")

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False] * len(self._indices(indices))

    def _indices(self, indices: Any) -> Sequence[int]:
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return list(indices)
