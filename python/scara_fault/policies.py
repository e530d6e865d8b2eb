"""Baseline policies, used exactly like a trained agent (SB3-style ``predict``).

All three take the environment (or its spaces) at construction and map
observations to actions; batched observations (shape ``(n, obs_dim)``) give batched
actions.
"""

from __future__ import annotations

from typing import Any, Literal

import gymnasium as gym
import numpy as np

from scara_fault.layout import ROLES, SUPERVISING_ROLES, obs_slice

__all__ = [
    "PRIORS",
    "PRIOR_ROLES",
    "RESIDUAL_SCALE",
    "AnalyticFTC",
    "AnalyticOr",
    "AnalyticPlus",
    "NoFTC",
    "RandomPolicy",
    "check_prior",
    "with_prior",
]

#: The priors a learned policy may be trained on top of (``scara-fault train --prior``).
PRIORS = ("analytic",)
#: The roles a prior applies to: the supervisor (:class:`AnalyticOr`) and the
#: controller (:class:`AnalyticPlus`).
PRIOR_ROLES = ("supervisor", "controller")
#: A learned controller's share of the action on the analytic prior: its output
#: (clipped to ``[-1, 1]``) times this is added to eq. 17's normalised correction, so
#: the residual moves the torque by at most a fifth of ``action_scale`` (4 N m, 4 N m,
#: 2 N at the defaults).
RESIDUAL_SCALE = 0.2


def _field(role: Any, name: str) -> Any:
    """The index (a slice or an int) of field ``name`` in ``role``'s observation."""
    return obs_slice(str(role), name)


def _core_of(env: Any) -> Any:
    base = getattr(env, "unwrapped", env)
    core = getattr(base, "_core", None)
    if core is None:
        raise TypeError(f"expected a ScaraFault-v0 environment, got {type(env).__name__}")
    return core


def _check_diagnostic(core: Any, who: str) -> None:
    """A ValueError unless ``core`` (an env's kernel, or None) observes the diagnostic
    entries ``who`` reads."""
    if core is not None and core.observation != "diagnostic":
        raise ValueError(
            f"{who} reads the observer's residuals, thresholds and diagnosis (observation='diagnostic'); "
            f"this env has observation={core.observation!r}, which has none of them"
        )


class AnalyticFTC:
    """The analytic fault-tolerant controller of the paper, as a policy.

    Supervisor role: engage accommodation as soon as a residual crossed its threshold
    during the last step (``threshold="adaptive"``: the velocity, torque or kinematic
    residual over its adaptive threshold, which is the kernel's alarm;
    ``threshold="calibrated"``: the same residuals with each family's and joint's
    threshold rescaled by a constant fitted on a suite's validation split,
    :mod:`scara_fault.calibration`; ``threshold="fixed"``: ``|e0_j| >
    fixed_threshold_j``), and stay engaged; the kernel narrows the adaptive laws to the
    isolation bank's diagnosis.

    Isolator role: after the first alarm, name the joint the kernel's isolation bank
    has isolated, and until it decides, the joints whose hypothesis it has not
    excluded (a set that only shrinks); every joint once all are excluded (several
    faults).

    Controller role: output the eq. 17 correction
    ``(I - diag H)^-1 (tau0 + f_hat) - tau0`` from the observer's estimates in the
    observation, normalised by ``action_scale`` and clipped to ``[-1, 1]``. The
    correction is held over the step, so this is a sampled version of what the
    supervisor role applies every physics step.

    Args:
        env: a ``ScaraFault-v0`` env (wrapped or not); role, action scale and fixed
            threshold are read from it; one whose ``observation`` is not ``"diagnostic"``
            is refused (it has no residuals). ``None`` requires ``role``.
        threshold: ``"adaptive"`` (default), ``"calibrated"`` or ``"fixed"``.
        fixed_threshold: per-joint fixed threshold; default the env's (0.02).
        calibration: the calibrated thresholds (``threshold="calibrated"``): a
            :class:`scara_fault.calibration.Calibration` or a ``(3, 3)`` array of
            constants on the peak ratios (rows velocity, torque, kinematic; columns
            q1..q3), each finite and > 0.
        role: override or give the role when ``env`` is ``None``.
        action_scale: override or give the controller action scale.
    """

    def __init__(
        self,
        env: Any = None,
        *,
        threshold: Literal["adaptive", "calibrated", "fixed"] = "adaptive",
        fixed_threshold: float | np.ndarray | None = None,
        calibration: Any = None,
        role: Literal["supervisor", "isolator", "controller"] | str | None = None,
        action_scale: np.ndarray | tuple[float, float, float] | None = None,
    ) -> None:
        if threshold not in ("adaptive", "calibrated", "fixed"):
            raise ValueError(f"threshold = {threshold!r}: expected 'adaptive', 'calibrated' or 'fixed'")
        self.scales = np.ones((3, 3))
        if threshold == "calibrated":
            if calibration is None:
                raise ValueError("threshold = 'calibrated' needs calibration= (scara_fault.calibration)")
            raw = getattr(calibration, "array", calibration)
            self.scales = np.array(raw, dtype=np.float64)
            if self.scales.shape != (3, 3) or not np.all(np.isfinite(self.scales)) or np.any(self.scales <= 0):
                raise ValueError(f"calibration = {raw!r}: expected a (3, 3) array of finite numbers > 0")
        elif calibration is not None:
            raise ValueError(f"calibration= is for threshold = 'calibrated', not {threshold!r}")
        core = _core_of(env) if env is not None else None
        _check_diagnostic(core, "AnalyticFTC")
        self.role = role or (core.role if core is not None else None)
        if self.role not in ROLES:
            raise ValueError(f"role = {self.role!r}: expected one of {list(ROLES)} (or pass env)")
        self.threshold = threshold
        if fixed_threshold is None:
            fixed_threshold = core.fixed_threshold if core is not None else 0.02
        self.fixed_threshold = np.broadcast_to(np.asarray(fixed_threshold, dtype=np.float64), (3,)).copy()
        if np.any(~np.isfinite(self.fixed_threshold)) or np.any(self.fixed_threshold <= 0):
            raise ValueError(f"fixed_threshold = {self.fixed_threshold.tolist()} must be finite and > 0")
        if action_scale is None:
            action_scale = core.action_scale if core is not None else (20.0, 20.0, 10.0)
        self.action_scale = np.asarray(action_scale, dtype=np.float64)

    def native_rule(self) -> tuple[str, tuple[float, ...] | None] | None:
        """The kernel's copy of this policy, if it has one (supervisor and isolator
        roles): the ``CoreBatch.rollout`` policy name and its fixed threshold. Rollouts
        (:func:`scara_fault.rollout.rollout_batch`) then run whole episodes in the
        kernel; a test compares both on the same episodes."""
        if self.role not in SUPERVISING_ROLES:
            return None
        if self.threshold == "calibrated":
            return ("analytic_calibrated", tuple(float(x) for x in self.scales.ravel()))
        if self.threshold == "adaptive":
            return ("analytic_adaptive", None)
        t = self.fixed_threshold
        return ("analytic_fixed", (float(t[0]), float(t[1]), float(t[2])))

    def alarm(self, obs: np.ndarray) -> np.ndarray:
        """Whether each observation shows a threshold crossing during the last step:
        adaptive: any of the velocity, torque and kinematic residuals over its
        threshold (the kernel's alarm); calibrated: any peak ratio over its calibrated
        constant; fixed: the velocity residual over the fixed threshold."""
        return np.any(self.joint_alarms(obs), axis=-1)

    def joint_alarms(self, obs: np.ndarray) -> np.ndarray:
        """Per-joint threshold crossings during the last step."""
        obs = np.asarray(obs, dtype=np.float64)
        role = self.role  # a controller observation has no peaks: obs_slice says so
        if self.threshold != "fixed":
            fams = ("peak_ratio", "peak_torque_ratio", "peak_kinematic_ratio")
            over = [obs[..., _field(role, f)] > self.scales[i] for i, f in enumerate(fams)]
            return np.any(np.stack(over, axis=-1), axis=-1)
        return obs[..., _field(role, "peak_residual")] > self.fixed_threshold

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[Any, Any]:
        obs = np.asarray(observation, dtype=np.float64)
        if self.role == "supervisor":
            engage = (obs[..., _field("supervisor", "engaged")] > 0.5) | self.alarm(obs)
            action = engage.astype(np.int64)
            return (int(action) if action.ndim == 0 else action), state
        if self.role == "isolator":
            # After the first alarm, name the isolation bank's joint once it has decided,
            # and until then every joint whose hypothesis it has not excluded (a set that
            # only shrinks).
            engaged = obs[..., _field("isolator", "engaged_joints")] > 0.5
            alarmed = self.alarm(obs) | np.any(engaged, axis=-1)
            decided = obs[..., _field("isolator", "isolated_joint")] > 0.5
            candidates = obs[..., _field("isolator", "excluded_joints")] < 0.5
            # Every joint excluded means several faults: accommodate them all.
            candidates = np.where(np.any(candidates, axis=-1, keepdims=True), candidates, True)
            named = np.where(np.any(decided, axis=-1, keepdims=True), decided, candidates)
            return (named & alarmed[..., None]).astype(np.int8), state
        h = obs[..., _field("controller", "h_estimate")]
        f_hat = obs[..., _field("controller", "f_hat")]
        tau0 = obs[..., _field("controller", "nominal_torque")]
        correction = (tau0 + f_hat) / (1.0 - h) - tau0
        return np.clip(correction / self.action_scale, -1.0, 1.0).astype(np.float32), state


class _OnPrior:
    """A learned policy run on the analytic FTC: ``predict`` asks ``self.policy`` and
    executes :meth:`combine` of the observation and its action (the subclasses say how
    the two combine); ``policy``'s recurrent state, if any, is passed through."""

    def __init__(self, policy: Any, name: str | None) -> None:
        self.policy = policy
        self.name = name or getattr(policy, "name", type(policy).__name__)

    def combine(self, observation: np.ndarray, learned: Any) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[Any, Any]:
        learned, state = self.policy.predict(
            observation, state=state, episode_start=episode_start, deterministic=deterministic
        )
        return self.combine(observation, learned), state


class AnalyticOr(_OnPrior):
    """A learned supervisor as a residual on the analytic FTC: engage when the analytic
    FTC (adaptive threshold) engages **or** when ``policy`` says so. The agent can only
    add engagements (earlier detections, faults the threshold misses), never withdraw
    the analytic FTC's; ``scara-fault train --prior analytic`` trains it that way (the
    OR sits in the env, below the observation normalisation, through :meth:`combine`),
    and a model file trained so records it (``prior`` in ``policy.npz``,
    ``train.json``), so loading it gives this wrapper. Supervisor role only.
    ``policy``'s recurrent state, if any, is passed through; ``policy=None`` gives only
    :meth:`combine` (what training uses).
    """

    role = "supervisor"

    def __init__(self, policy: Any, name: str | None = None) -> None:
        super().__init__(policy, name)
        self.prior = AnalyticFTC(None, role="supervisor", threshold="adaptive")

    def combine(self, observation: np.ndarray, learned: Any) -> Any:
        """The executed action: the analytic FTC's engagement on ``observation`` OR
        the agent's ``learned`` one."""
        prior, _ = self.prior.predict(observation)
        both = np.maximum(np.asarray(learned).astype(np.int64).reshape(np.shape(prior)), prior)
        return int(both) if both.ndim == 0 else both


class AnalyticPlus(_OnPrior):
    """A learned controller as a residual on eq. 17: the executed correction is the
    analytic FTC's (``(I - diag H)^-1 (tau0 + f_hat) - tau0``, normalised by the
    action scale) plus :data:`RESIDUAL_SCALE` times ``policy``'s output (clipped to
    ``[-1, 1]``), the sum clipped to ``[-1, 1]``; the residual acts only while the
    adaptive laws run (the observation's ``adapting``: after the kernel's alarm), so
    before it the action is the analytic FTC's (zero). A policy that outputs 0 is the
    analytic FTC exactly. ``scara-fault train --role controller --prior analytic``
    trains it that way (through :meth:`combine`, below the observation
    normalisation), and the model files record it, so loading one gives this wrapper.
    Controller role only; ``env`` (or ``action_scale``) gives the prior its action
    scale as for :class:`AnalyticFTC`; ``policy=None`` gives only :meth:`combine`.
    """

    role = "controller"

    def __init__(
        self,
        policy: Any,
        env: Any = None,
        *,
        name: str | None = None,
        action_scale: np.ndarray | tuple[float, float, float] | None = None,
    ) -> None:
        super().__init__(policy, name)
        self.prior = AnalyticFTC(env, role="controller", action_scale=action_scale)

    def combine(self, observation: np.ndarray, learned: Any) -> np.ndarray:
        """The executed correction on ``observation`` given the agent's ``learned`` one."""
        base, _ = self.prior.predict(observation)
        adapting = np.asarray(observation)[..., _field("controller", "adapting")] > 0.5
        residual = np.clip(np.asarray(learned, dtype=np.float64).reshape(base.shape), -1.0, 1.0)
        residual = np.where(adapting[..., None], RESIDUAL_SCALE * residual, 0.0)
        return np.clip(base + residual, -1.0, 1.0).astype(np.float32)


def check_prior(prior: str | None, role: str) -> None:
    """A ValueError unless ``prior`` is None or one of :data:`PRIORS` in one of
    :data:`PRIOR_ROLES` (what training and loading a model file both check)."""
    if prior is not None and (prior not in PRIORS or role not in PRIOR_ROLES):
        raise ValueError(
            f"prior = {prior!r} in role {role!r}: expected None or one of {list(PRIORS)}, "
            f"for the roles {list(PRIOR_ROLES)}"
        )


def with_prior(
    policy: Any,
    prior: str,
    role: str,
    env: Any = None,
    name: str | None = None,
    action_scale: np.ndarray | tuple[float, float, float] | None = None,
) -> Any:
    """``policy`` on ``prior`` in ``role``: :class:`AnalyticOr` (supervisor) or
    :class:`AnalyticPlus` (controller, its action scale from ``env`` or
    ``action_scale``); a clear error for another prior or role (:func:`check_prior`)."""
    check_prior(prior, role)
    _check_diagnostic(_core_of(env) if env is not None else None, f"prior = {prior!r}")
    if role == "supervisor":
        return AnalyticOr(policy, name=name)
    return AnalyticPlus(policy, env, name=name, action_scale=action_scale)


class NoFTC:
    """Never accommodate: action 0 (supervisor) or a zero correction (controller)."""

    def __init__(
        self, env: Any = None, *, role: Literal["supervisor", "isolator", "controller"] | str | None = None
    ) -> None:
        self.role = role or _core_of(env).role

    def native_rule(self) -> tuple[str, None]:
        """The kernel's copy of this policy (any role; see :meth:`AnalyticFTC.native_rule`)."""
        return ("never", None)

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[Any, Any]:
        obs = np.asarray(observation)
        batch = obs.shape[:-1]
        if self.role == "supervisor":
            return (0 if not batch else np.zeros(batch, dtype=np.int64)), state
        if self.role == "isolator":
            return np.zeros((*batch, 3), dtype=np.int8), state
        return np.zeros((*batch, 3), dtype=np.float32), state


class RandomPolicy:
    """Random actions, seeded. Supervisor: engage with probability ``engage_prob`` per
    step (a random supervisor raises false alarms); controller: uniform in ``[-1, 1]³``.

    The benchmark and the studies call :meth:`reset_episodes` with each sub-env's
    episode seed, which gives every episode its own stream: its actions then depend on
    ``(seed, episode seed)`` only, not on the batch size or on which episodes share a
    batch. Without that call one stream serves the whole batch.
    """

    def __init__(
        self,
        env: Any = None,
        *,
        seed: int | None = 0,
        engage_prob: float = 0.01,
        role: Literal["supervisor", "isolator", "controller"] | str | None = None,
    ) -> None:
        if not 0.0 <= engage_prob <= 1.0:
            raise ValueError(f"engage_prob = {engage_prob} is out of range: must be in [0, 1]")
        self.role = role or _core_of(env).role
        self.engage_prob = engage_prob
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self._streams: list[np.random.Generator] | None = None
        self._block: np.ndarray | None = None
        self._at = 0
        self._space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)

    #: Steps of each stream drawn at once (a stream's doubles are one sequence, so a
    #: block of draws equals the draws one step at a time, bit for bit).
    _BLOCK = 256

    def reset_episodes(self, episode_seeds: Any) -> None:
        """One stream per sub-env from here on, seeded by ``(seed, episode seed)``."""
        base = [] if self.seed is None else [int(self.seed)]
        self._streams = [np.random.default_rng([*base, int(s)]) for s in episode_seeds]
        self._block = None
        self._at = 0

    def _uniform(self, shape: tuple[int, ...]) -> np.ndarray:
        streams = self._streams
        if streams is None or not shape or shape[0] != len(streams):
            return self.rng.random(shape)
        block = self._block
        if block is None or self._at == block.shape[1] or block.shape[2:] != shape[1:]:
            if block is not None and self._at < block.shape[1]:
                raise RuntimeError("RandomPolicy: the action shape changed within an episode batch")
            block = self._block = np.stack([g.random((self._BLOCK, *shape[1:])) for g in streams])
            self._at = 0
        self._at += 1
        return block[:, self._at - 1]

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[Any, Any]:
        obs = np.asarray(observation)
        batch = obs.shape[:-1]
        if self.role == "supervisor":
            engaged = obs[..., _field("supervisor", "engaged")] > 0.5
            action = (engaged | (self._uniform(batch) < self.engage_prob)).astype(np.int64)
            return (int(action) if not batch else action), state
        if self.role == "isolator":
            engaged = obs[..., _field("isolator", "engaged_joints")] > 0.5
            return (engaged | (self._uniform((*batch, 3)) < self.engage_prob)).astype(np.int8), state
        return (2.0 * self._uniform((*batch, 3)) - 1.0).astype(np.float32), state
