"""A NumPy forward pass of a small stable-baselines3 MLP policy, so that a trained
supervisor ships as a few kilobytes of ``.npz`` and runs without torch."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["MLPPolicy", "export_sb3"]


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0)


_ACT: dict[str, Callable[[np.ndarray], np.ndarray]] = {"tanh": np.tanh, "relu": _relu}


class MLPPolicy:
    """Deterministic policy: ``obs -> (normalise) -> hidden layers -> output``; the action is the
    argmax of the output (``Discrete``, supervisor) or its sign (``MultiBinary``
    logits, isolator)."""

    def __init__(
        self,
        weights: list[np.ndarray],
        biases: list[np.ndarray],
        activation: str,
        role: str,
        name: str = "mlp",
        obs_mean: np.ndarray | None = None,
        obs_std: np.ndarray | None = None,
        obs_clip: float | None = None,
    ) -> None:
        if activation not in _ACT:
            raise ValueError(f"activation = {activation!r}: expected one of {list(_ACT)}")
        if len(weights) != len(biases) or not weights:
            raise ValueError("weights and biases must be non-empty lists of equal length")
        self.weights = [np.asarray(w, dtype=np.float64) for w in weights]
        self.biases = [np.asarray(b, dtype=np.float64) for b in biases]
        self.activation = activation
        self.role = role
        self.name = name
        self.obs_mean = obs_mean
        self.obs_std = obs_std
        self.obs_clip = obs_clip

    @classmethod
    def load(cls, path: str | Path, role: str | None = None) -> MLPPolicy:
        """Load a ``.npz`` written by :func:`export_sb3`."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"policy file {str(path)!r} does not exist")
        import zipfile

        try:
            with np.load(path, allow_pickle=False) as z:
                n = int(z["layers"])
                if not 1 <= n <= 64:
                    raise ValueError(f"layers = {n} is out of range: must be in [1, 64]")
                ws = [np.asarray(z[f"w{i}"], dtype=np.float64) for i in range(n)]
                bs = [np.asarray(z[f"b{i}"], dtype=np.float64) for i in range(n)]
                act = str(z["activation"])
                saved_role = str(z["role"])
                norm = {k: np.asarray(z[k], dtype=np.float64) for k in ("obs_mean", "obs_std", "obs_clip") if k in z}
        except (OSError, EOFError, KeyError, ValueError, TypeError, zipfile.BadZipFile) as exc:
            raise ValueError(f"{path} is not a readable scara-fault MLP policy (.npz): {exc}") from None
        bad = [f"w{i}" for i, w in enumerate(ws) if not np.all(np.isfinite(w))]
        bad += [f"b{i}" for i, b in enumerate(bs) if not np.all(np.isfinite(b))]
        bad += [k for k, v in norm.items() if not np.all(np.isfinite(v))]
        if bad:
            raise ValueError(f"{path}: the policy's weights are not finite ({', '.join(bad)})")
        if role is not None and role != saved_role:
            raise ValueError(f"{path} is a {saved_role!r} policy, not a {role!r} one")
        clip = float(norm["obs_clip"]) if "obs_clip" in norm else None
        return cls(
            ws,
            bs,
            act,
            saved_role,
            name=path.stem,
            obs_mean=norm.get("obs_mean"),
            obs_std=norm.get("obs_std"),
            obs_clip=clip,
        )

    def forward(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float64)
        expected = self.weights[0].shape[1]
        if x.shape[-1] != expected:
            raise ValueError(
                f"this policy takes observations of {expected} entries, got {x.shape[-1]}: it was trained "
                "on another observation layout (scara_fault.layout) and must be retrained"
            )
        if self.obs_mean is not None and self.obs_std is not None:
            x = (x - self.obs_mean) / self.obs_std
            if self.obs_clip is not None:
                x = np.clip(x, -self.obs_clip, self.obs_clip)
        f = _ACT[self.activation]
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = x @ w.T + b
            if i < len(self.weights) - 1:
                x = f(x)
        return x

    def predict(
        self, observation: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[Any, Any]:
        out = self.forward(observation)
        if self.role == "isolator":
            return (out > 0.0).astype(np.int8), state
        a = np.argmax(out, axis=-1)
        return (int(a) if np.ndim(a) == 0 else a.astype(np.int64)), state


def export_sb3(model: Any, path: str | Path, role: str) -> Path:
    """Write the deterministic actor of an SB3 PPO/A2C (``MlpPolicy``) or DQN model."""
    import torch

    policy = model.policy
    if hasattr(policy, "q_net"):  # DQN: q_net.q_net is Linear/act/.../Linear
        layers = [m for m in policy.q_net.q_net if isinstance(m, torch.nn.Linear)]
        acts = [m for m in policy.q_net.q_net if not isinstance(m, torch.nn.Linear)]
    else:  # PPO/A2C: shared features are the identity for MlpPolicy
        layers = [m for m in policy.mlp_extractor.policy_net if isinstance(m, torch.nn.Linear)]
        acts = [m for m in policy.mlp_extractor.policy_net if not isinstance(m, torch.nn.Linear)]
        layers.append(policy.action_net)
    act = "tanh" if any(isinstance(a, torch.nn.Tanh) for a in acts) else "relu"
    arrays: dict[str, Any] = {"layers": np.int64(len(layers)), "activation": np.str_(act), "role": np.str_(role)}
    for i, lin in enumerate(layers):
        arrays[f"w{i}"] = lin.weight.detach().cpu().numpy().astype(np.float64)
        arrays[f"b{i}"] = lin.bias.detach().cpu().numpy().astype(np.float64)
    path = Path(path)
    np.savez(path, **arrays)
    return path
