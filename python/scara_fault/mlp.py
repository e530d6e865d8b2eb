"""NumPy forward passes of small stable-baselines3 policies, so that a trained agent
ships as a few kilobytes of ``.npz`` and runs without torch.

- :class:`MLPPolicy`: PPO/A2C/DQN ``MlpPolicy`` and the SAC/TD3 actors.
- :class:`LSTMPolicy`: sb3-contrib's RecurrentPPO ``MlpLstmPolicy`` (its actor LSTM,
  then the MLP head), keeping one hidden state per sub-env.

:func:`export_sb3` writes either from a trained model (with VecNormalize's observation
scaling folded in), :func:`load_npz` reads either back.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["LSTMPolicy", "MLPPolicy", "export_sb3", "load_npz"]


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))


_ACT: dict[str, Callable[[np.ndarray], np.ndarray]] = {"tanh": np.tanh, "relu": _relu}

#: How the network's last layer becomes an action: ``argmax`` (Discrete logits or DQN
#: Q-values, supervisor), ``sign`` (MultiBinary logits, isolator), ``tanh`` (SAC and
#: TD3 actors: squashed into [-1, 1]) or ``clip`` (a PPO Gaussian's mean, clipped to
#: [-1, 1]; controller) or ``joint_set`` (the argmax of a ``Discrete(8)`` isolator's
#: logits as the joints it names: :data:`scara_fault.env.JOINT_SETS`).
OUTPUTS = ("argmax", "sign", "tanh", "clip", "joint_set")
_DEFAULT_OUTPUT = {"supervisor": "argmax", "isolator": "sign", "controller": "clip"}


def _action(out: np.ndarray, output: str) -> Any:
    if output == "sign":
        return (out > 0.0).astype(np.int8)
    if output == "tanh":
        return np.tanh(out).astype(np.float32)
    if output == "clip":
        return np.clip(out, -1.0, 1.0).astype(np.float32)
    if output == "joint_set":
        from scara_fault.env import JOINT_SETS

        return JOINT_SETS[np.argmax(out, axis=-1)]
    a = np.argmax(out, axis=-1)
    return int(a) if np.ndim(a) == 0 else a.astype(np.int64)


class _Normalised:
    """The observation scaling VecNormalize applied in training."""

    obs_mean: np.ndarray | None
    obs_std: np.ndarray | None
    obs_clip: float | None
    in_dim: int

    def _input(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float64)
        if x.shape[-1] != self.in_dim:
            raise ValueError(
                f"this policy takes observations of {self.in_dim} entries, got {x.shape[-1]}: it was trained "
                "on another observation layout (scara_fault.layout) or history and must be retrained"
            )
        if self.obs_mean is not None and self.obs_std is not None:
            x = (x - self.obs_mean) / self.obs_std
            if self.obs_clip is not None:
                x = np.clip(x, -self.obs_clip, self.obs_clip)
        return x


class MLPPolicy(_Normalised):
    """Deterministic policy: ``obs -> (normalise) -> hidden layers -> output``; the action is
    the output turned by ``output`` (see ``OUTPUTS``): the argmax (``Discrete``,
    supervisor), its sign (``MultiBinary`` logits, isolator), or for the controller's
    ``Box`` its tanh (SAC/TD3) or clip (PPO) into [-1, 1]."""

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
        output: str | None = None,
    ) -> None:
        if activation not in _ACT:
            raise ValueError(f"activation = {activation!r}: expected one of {list(_ACT)}")
        if len(weights) != len(biases) or not weights:
            raise ValueError("weights and biases must be non-empty lists of equal length")
        output = output or _DEFAULT_OUTPUT.get(role, "argmax")
        if output not in OUTPUTS:
            raise ValueError(f"output = {output!r}: expected one of {list(OUTPUTS)}")
        self.weights = [np.asarray(w, dtype=np.float64) for w in weights]
        self.biases = [np.asarray(b, dtype=np.float64) for b in biases]
        self.activation = activation
        self.role = role
        self.name = name
        self.obs_mean = obs_mean
        self.obs_std = obs_std
        self.obs_clip = obs_clip
        self.output = output
        self.in_dim = self.weights[0].shape[1]

    @classmethod
    def load(cls, path: str | Path, role: str | None = None) -> MLPPolicy:
        """Load a ``.npz`` written by :func:`export_sb3` (an MLP; :func:`load_npz` reads both kinds)."""
        pol = load_npz(path, role)
        if not isinstance(pol, cls):
            raise ValueError(f"{path} holds a {type(pol).__name__}, not an MLP policy")
        return pol

    def forward(self, obs: np.ndarray) -> np.ndarray:
        x = self._input(obs)
        f = _ACT[self.activation]
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = x @ w.T + b
            if i < len(self.weights) - 1:
                x = f(x)
        return x

    def predict(
        self, observation: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[Any, Any]:
        return _action(self.forward(observation), self.output), state


class LSTMPolicy(_Normalised):
    """RecurrentPPO's deterministic actor: ``obs -> (normalise) -> LSTM -> MLP head ->
    output``. ``predict`` takes and returns the LSTM state ``(h, c)`` (each of shape
    ``(n_envs, hidden)``, or ``(hidden,)`` for one observation); ``episode_start``
    (True where a sub-env's episode begins) zeroes a sub-env's state, as SB3 does."""

    def __init__(
        self,
        lstm: dict[str, np.ndarray],
        weights: list[np.ndarray],
        biases: list[np.ndarray],
        activation: str,
        role: str,
        name: str = "lstm",
        obs_mean: np.ndarray | None = None,
        obs_std: np.ndarray | None = None,
        obs_clip: float | None = None,
        output: str | None = None,
    ) -> None:
        self.head = MLPPolicy(weights, biases, activation, role, name, output=output)
        self.w_ih = np.asarray(lstm["w_ih"], dtype=np.float64)
        self.w_hh = np.asarray(lstm["w_hh"], dtype=np.float64)
        self.bias = np.asarray(lstm["b_ih"], dtype=np.float64) + np.asarray(lstm["b_hh"], dtype=np.float64)
        self.hidden = self.w_hh.shape[1]
        if self.w_ih.shape[0] != 4 * self.hidden or self.head.in_dim != self.hidden:
            raise ValueError("the LSTM's gate weights and the head's input do not fit together")
        self.role = role
        self.name = name
        self.output = self.head.output
        self.obs_mean = obs_mean
        self.obs_std = obs_std
        self.obs_clip = obs_clip
        self.in_dim = self.w_ih.shape[1]

    def predict(
        self, observation: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[Any, Any]:
        x = self._input(observation)
        single = x.ndim == 1
        x = np.atleast_2d(x)
        if state is None:
            h = np.zeros((len(x), self.hidden))
            c = np.zeros((len(x), self.hidden))
        else:
            h, c = (np.atleast_2d(np.asarray(s, dtype=np.float64)) for s in state)
        if episode_start is not None:
            keep = 1.0 - np.asarray(episode_start, dtype=np.float64).reshape(-1, 1)
            h, c = h * keep, c * keep
        gates = x @ self.w_ih.T + h @ self.w_hh.T + self.bias
        i, f, g, o = np.split(gates, 4, axis=-1)  # PyTorch's gate order
        c = _sigmoid(f) * c + _sigmoid(i) * np.tanh(g)
        h = _sigmoid(o) * np.tanh(c)
        out = self.head.forward(h)
        if single:
            return _action(out[0], self.output), (h[0], c[0])
        return _action(out, self.output), (h, c)


#: The most a ``.npz`` policy may unpack to (bytes): far above any policy this package
#: exports (the shipped ones are under 1 MB), far below what would exhaust memory.
MAX_NPZ_BYTES = 256 * 2**20


def check_npz_size(path: str | Path) -> None:
    """Refuse a ``.npz`` whose members unpack to more than :data:`MAX_NPZ_BYTES` (a
    small compressed file can unpack to gigabytes), before anything is decompressed."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            total = sum(i.file_size for i in z.infolist())
    except (OSError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path} is not a readable scara-fault policy (.npz): {exc}") from None
    if total > MAX_NPZ_BYTES:
        raise ValueError(
            f"{path} unpacks to {total / 2**20:.0f} MiB; a policy file may unpack to at most "
            f"{MAX_NPZ_BYTES / 2**20:.0f} MiB"
        )


def load_npz(path: str | Path, role: str | None = None) -> MLPPolicy | LSTMPolicy:
    """Load a ``.npz`` policy written by :func:`export_sb3` (``allow_pickle=False``: runs no code).

    Raises FileNotFoundError, or ValueError naming what is wrong (unreadable, weights not
    finite, another role's policy)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"policy file {str(path)!r} does not exist")
    import zipfile

    check_npz_size(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            n = int(z["layers"])
            if not 1 <= n <= 64:
                raise ValueError(f"layers = {n} is out of range: must be in [1, 64]")
            ws = [np.asarray(z[f"w{i}"], dtype=np.float64) for i in range(n)]
            bs = [np.asarray(z[f"b{i}"], dtype=np.float64) for i in range(n)]
            act = str(z["activation"])
            saved_role = str(z["role"])
            output = str(z["output"]) if "output" in z else None
            kind = str(z["kind"]) if "kind" in z else "mlp"
            norm = {k: np.asarray(z[k], dtype=np.float64) for k in ("obs_mean", "obs_std", "obs_clip") if k in z}
            lstm = (
                {k: np.asarray(z[f"lstm_{k}"], dtype=np.float64) for k in ("w_ih", "w_hh", "b_ih", "b_hh")}
                if (kind == "lstm")
                else {}
            )
    except (OSError, EOFError, KeyError, ValueError, TypeError, MemoryError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path} is not a readable scara-fault policy (.npz): {exc}") from None
    if kind not in ("mlp", "lstm"):
        raise ValueError(f"{path}: kind = {kind!r}: expected 'mlp' or 'lstm'")
    bad = [f"w{i}" for i, w in enumerate(ws) if not np.all(np.isfinite(w))]
    bad += [f"b{i}" for i, b in enumerate(bs) if not np.all(np.isfinite(b))]
    bad += [k for k, v in {**norm, **lstm}.items() if not np.all(np.isfinite(v))]
    if bad:
        raise ValueError(f"{path}: the policy's weights are not finite ({', '.join(bad)})")
    if role is not None and role != saved_role:
        raise ValueError(f"{path} is a {saved_role!r} policy, not a {role!r} one")
    kw: dict[str, Any] = {
        "name": path.stem,
        "obs_mean": norm.get("obs_mean"),
        "obs_std": norm.get("obs_std"),
        "obs_clip": float(norm["obs_clip"]) if "obs_clip" in norm else None,
        "output": output,
    }
    if kind == "lstm":
        return LSTMPolicy(lstm, ws, bs, act, saved_role, **kw)
    return MLPPolicy(ws, bs, act, saved_role, **kw)


def _linears(seq: Any) -> tuple[list[Any], str]:
    import torch

    layers = [m for m in seq if isinstance(m, torch.nn.Linear)]
    acts = [m for m in seq if not isinstance(m, torch.nn.Linear)]
    return layers, "tanh" if any(isinstance(a, torch.nn.Tanh) for a in acts) else "relu"


def export_sb3(model: Any, path: str | Path, role: str, norm: Any = None, extra: dict[str, Any] | None = None) -> Path:
    """Write the deterministic actor of an SB3 model as ``.npz``: PPO/A2C or DQN
    (``MlpPolicy``), SAC or TD3 (their actor), RecurrentPPO (``MlpLstmPolicy``, actor LSTM
    and head). ``norm`` (a ``VecNormalize``) folds its observation scaling in; ``extra``
    adds entries (``history``)."""
    policy = model.policy
    arrays: dict[str, Any] = {"role": np.str_(role), "kind": np.str_("mlp")}
    output = _DEFAULT_OUTPUT.get(role, "argmax")
    if hasattr(policy, "q_net"):  # DQN: q_net.q_net is Linear/act/.../Linear
        layers, act = _linears(policy.q_net.q_net)
    elif hasattr(policy, "actor") and hasattr(policy.actor, "latent_pi"):  # SAC: tanh(mu(latent_pi))
        layers, act = _linears(policy.actor.latent_pi)
        layers.append(policy.actor.mu)
        output = "tanh"
    elif hasattr(policy, "actor") and hasattr(policy.actor, "mu"):  # TD3: mu ends with Tanh
        layers, act = _linears(list(policy.actor.mu)[:-1])
        output = "tanh"
    else:  # PPO/A2C/RecurrentPPO: the policy branch of mlp_extractor, then action_net
        layers, act = _linears(policy.mlp_extractor.policy_net)
        layers.append(policy.action_net)
        from scara_fault.env import JOINT_SETS

        if role == "isolator" and getattr(model.action_space, "n", None) == len(JOINT_SETS):
            output = "joint_set"  # isolator_action="joint_set": the benchmark's env takes the mask
        lstm = getattr(policy, "lstm_actor", None)
        if lstm is not None:
            if lstm.num_layers != 1:
                raise ValueError(f"the torch-free export supports a one-layer LSTM, this one has {lstm.num_layers}")
            arrays["kind"] = np.str_("lstm")
            for k in ("w_ih", "w_hh", "b_ih", "b_hh"):
                attr = ("weight_" if k[0] == "w" else "bias_") + k[2:] + "_l0"
                arrays[f"lstm_{k}"] = getattr(lstm, attr).detach().cpu().numpy().astype(np.float64)
    arrays.update(layers=np.int64(len(layers)), activation=np.str_(act), output=np.str_(output))
    for i, lin in enumerate(layers):
        arrays[f"w{i}"] = lin.weight.detach().cpu().numpy().astype(np.float64)
        arrays[f"b{i}"] = lin.bias.detach().cpu().numpy().astype(np.float64)
    if norm is not None:
        arrays.update(
            obs_mean=norm.obs_rms.mean.astype(np.float64),
            obs_std=np.sqrt(norm.obs_rms.var.astype(np.float64) + norm.epsilon),
            obs_clip=np.float64(norm.clip_obs),
        )
    arrays.update(extra or {})
    path = Path(path)
    np.savez(path, **arrays)
    return path
