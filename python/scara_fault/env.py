"""``ScaraFault-v0``: the single-environment Gymnasium interface to the Rust kernel."""

from __future__ import annotations

import importlib.util
from typing import Any, Literal, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from scara_fault._core import CONFIG_TABLE, FAULT_KIND_TABLE, FAULT_KINDS, FAULT_PROFILES, CoreEnv
from scara_fault.layout import (
    ROLES,
    ObservationKind,
    action_space_spec,
    check_observation,
    obs_bounds,
    obs_names,
    obs_table,
)

__all__ = [
    "ScaraFaultEnv",
    "SUPERVISOR_OBS_NAMES",
    "ISOLATOR_OBS_NAMES",
    "CONTROLLER_OBS_NAMES",
    "JOINT_SETS",
    "decode_faults",
    "joint_set_mask",
    "make_spaces",
]

SUPERVISOR_OBS_NAMES: tuple[str, ...] = obs_names("supervisor")
ISOLATOR_OBS_NAMES: tuple[str, ...] = obs_names("isolator")
CONTROLLER_OBS_NAMES: tuple[str, ...] = obs_names("controller")

_OPTION_KEYS = ("faults", "healthy")


ISOLATOR_ACTIONS = ("multi_binary", "multi_discrete", "joint_set")

#: ``isolator_action="joint_set"``: action ``k`` of ``Discrete(8)`` names the joints of
#: row ``k`` (bit ``j`` of ``k`` is joint ``q{j+1}``: 0 names none, 1 = q1, 2 = q2,
#: 3 = q1 and q2, ..., 7 = all three).
JOINT_SETS = np.array([[(k >> j) & 1 for j in range(3)] for k in range(8)], dtype=np.int8)
JOINT_SETS.setflags(write=False)


def joint_set_mask(action: Any, name: str = "action") -> np.ndarray:
    """The ``MultiBinary(3)`` rows of ``joint_set`` actions (an int, or an array of them,
    each in ``[0, 7]``); a TypeError/ValueError naming ``name`` otherwise."""
    a = np.asarray(action)
    if a.dtype.kind not in "iu" or a.ndim > 1:
        raise TypeError(
            f"{name} must be an integer (or a 1-d array of them) in [0, 7], got {a.dtype} of shape {a.shape}"
        )
    hi = len(JOINT_SETS) - 1
    if a.size and (a.min() < 0 or a.max() > hi):
        bad = a.ravel()[np.flatnonzero((a.ravel() < 0) | (a.ravel() > hi))[0]]
        raise ValueError(
            f"{name} = {bad} is out of range: a joint set of Discrete({hi + 1}) is an integer in [0, {hi}]"
        )
    return JOINT_SETS[a]


#: The most observations ``history`` stacks.
MAX_HISTORY = 64


def check_count(value: Any, name: str, hi: int, extra: str = "") -> int:
    """``value`` as an int in ``[1, hi]``, or a TypeError/ValueError naming ``name``."""
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if not 1 <= value <= hi:
        raise ValueError(f"{name} = {value} is out of range: must be an integer in [1, {hi}]{extra}")
    return int(value)


def check_isolator_action(value: Any, role: str) -> str:
    """``isolator_action`` checked: one of :data:`ISOLATOR_ACTIONS`, and not the default
    only for the isolator role."""
    if value not in ISOLATOR_ACTIONS:
        raise ValueError(f"isolator_action = {value!r}: expected one of {list(ISOLATOR_ACTIONS)}")
    if value != "multi_binary" and role != "isolator":
        raise ValueError(f"isolator_action = {value!r} applies to role='isolator' only, not {role!r}")
    return str(value)


def make_spaces(
    role: str,
    obs_dim: int | None = None,
    history: int = 1,
    isolator_action: str = "multi_binary",
    observation: str = "diagnostic",
) -> tuple[spaces.Box, spaces.Space[Any]]:
    """The single-env observation and action spaces of a role (from the kernel's layout
    of ``observation``), the observation tiled ``history`` times (the last
    observations, newest first). The
    isolator's ``MultiBinary(3)`` is ``MultiDiscrete([2, 2, 2])`` with
    ``isolator_action="multi_discrete"`` (the same 0/1 actions, for clients that refuse
    ``MultiBinary``: RLlib, skrl, Tianshou)."""
    low, high = obs_bounds(role, observation)
    if obs_dim is not None and obs_dim != low.shape[0]:
        raise RuntimeError(
            f"the kernel's {role} {observation!r} observation has {obs_dim} entries, its layout {low.shape[0]}"
        )
    a = action_space_spec(role)
    action: spaces.Space[Any]
    if a["kind"] == "Discrete":
        action = spaces.Discrete(a["n"])
    elif a["kind"] == "MultiBinary" and isolator_action == "multi_discrete":
        action = spaces.MultiDiscrete([2] * a["n"])
    elif a["kind"] == "MultiBinary" and isolator_action == "joint_set":
        action = spaces.Discrete(2 ** a["n"])
    elif a["kind"] == "MultiBinary":
        action = spaces.MultiBinary(a["n"])
    elif a["kind"] == "Box":
        action = spaces.Box(a["low"], a["high"], shape=tuple(a["shape"]), dtype=np.float32)
    else:  # pragma: no cover - a kernel space this package does not know
        raise RuntimeError(f"the kernel's {role} action space {a['kind']!r} has no Gymnasium counterpart here")
    return spaces.Box(np.tile(low, history), np.tile(high, history), dtype=np.float64), action


def seed_error(seed: Any, name: str = "seed") -> Exception | None:
    """A TypeError/ValueError for an invalid seed, or None."""
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool):
        return TypeError(f"{name} must be an int or None, got {type(seed).__name__}")
    if not 0 <= seed < 2**64:
        return ValueError(f"{name} = {seed} is out of range: must be in [0, 2**64)")
    return None


_HUMAN = ["human"] if importlib.util.find_spec("matplotlib") is not None else []


class ScaraFaultEnv(gym.Env[np.ndarray, Any]):
    r"""
    ## Description
    A three-link RRP SCARA arm (two revolute joints about vertical axes, then a
    vertical prismatic joint, ``q3`` positive downward) tracks a reference trajectory
    under computed-torque control with a nominal model, while faults are injected at
    random: friction (viscous, Coulomb, Stribeck), misbalance, actuator faults (loss
    of effectiveness, bias, lock-in-place, reduced saturation) and sensor faults
    (bias, drift, stuck, noise bursts), with abrupt, incipient, intermittent or
    state-activated profiles. A velocity-level RBF-network observer produces
    residuals ``e0 = v_hat - q'``; a torque-space and a kinematic residual join it,
    each with a threshold that is a bound valid over the whole uncertainty box, and an
    isolation bank names the faulty joint and category (``docs/theory.md``). Once
    accommodation engages, the adaptive laws of the diagnosed class learn the fault
    and the controller switches to ``tau = (I - diag H)^-1 (tau0 + f_hat)``
    (Khireddine & Ouarhlent, eqs. 16-17, made consistent as in the README).
    The plant is integrated with RK4 at ``dt`` (default 1 ms), split into equal
    sub-steps after the onset of a friction fault too stiff for one step
    (``docs/theory.md``); one ``step`` is ``frame_skip`` physics steps (default 10, i.e. 10 ms) with the action held.

    ## Action Space
    ``role="supervisor"`` (default): ``Discrete(2)``. ``0`` = keep monitoring,
    ``1`` = engage accommodation. Engagement latches until the next reset; the
    adaptive laws then follow the kernel's isolation bank: ``H`` for an isolated
    actuator fault, the RBF networks for a component fault, dead reckoning of the
    position (no adaptation) for a sensor fault, every law on every joint while the
    bank is undecided.

    ``role="isolator"``: ``MultiBinary(3)``: the joint(s) to accommodate now. The
    named set replaces the previous one each step (it may shrink as the diagnosis
    narrows); the first non-empty set is the engagement (alarm) time. Accepts exactly
    what ``MultiBinary(3).contains`` accepts: any numeric array of 0/1, floats included
    (SB3, RLlib and PufferLib send those). The supervisor likewise accepts exactly what
    ``Discrete(2).contains`` accepts.

    ``role="controller"``: ``Box(-1, 1, (3,), float32)``, a torque correction added to
    the nominal controller's output, scaled by ``action_scale`` (default
    ``(20 N m, 20 N m, 10 N)``). A finite value outside ``[-1, 1]`` is clipped to it,
    as MuJoCo clamps a control to its range (so an unclipped Gaussian sample acts as its
    clipped value); NaN and infinities are refused. The observer's adaptive laws start at the kernel's
    own alarm (narrowed by the isolation bank as above), so its fault estimates appear
    in the observation.

    ## Observation Space
    ``Box(low, high, (n,), float64)`` with every entry clipped to ``±1e6`` (flags in
    ``[0, 1]``, thresholds and peak ratios ``>= 0``). Never the ground-truth fault.
    The layout is the kernel's (``src/obs.rs``); ``scara_fault.layout.obs_slice(role,
    name)`` finds a field, ``SUPERVISOR_OBS_NAMES`` / ``ISOLATOR_OBS_NAMES`` /
    ``CONTROLLER_OBS_NAMES`` name every entry. The residuals and their thresholds
    (derivation in ``docs/theory.md``):

    - ``residual`` / ``threshold``: velocity residual of the RBF observer and its
      adaptive threshold, a bound valid over the whole uncertainty box;
    - ``torque_residual`` / ``torque_threshold``: the same information in joint-torque
      space (a filtered estimate of the unexplained torque) and its healthy bound;
    - ``kinematic_residual`` / ``kinematic_threshold``: position vs integrated
      velocity, which position-sensor faults break;
    - ``excluded_joints``, ``isolated_joint``, ``isolated_category``: the isolation
      bank's state (one-hot; all zero while undecided).

    {observation_tables}

    ``observation="measurements"`` ("RL alone") replaces all of the above by what the
    arm's sensors and the trajectory generator give, so that an agent must detect by
    itself: no residual, threshold, peak or isolation entry (the episodes, rewards and
    infos are the same as with the default ``"diagnostic"``). The analytic FTC and
    the calibrated rule read the diagnostic entries and refuse such an env.

    {measurement_tables}

    ## Rewards
    ``reward = tracking + false_alarm + delay + control + score``, each term in
    ``info`` (``reward_*``). With ``reward_mode="score"`` (supervising roles) only
    ``reward_score`` is non-zero and an episode's return is the benchmark's episode
    score: 100 for a healthy episode that never engages (paid as ``100 dt /
    score_horizon`` per step and taken back on engagement), ``100 exp(-delay / 0.25 s)``
    paid once when accommodation engages at or after a fault's onset, 0 for a
    premature, missed or false alarm; with ``healthy_prob=0.5`` the expected return is
    the composite score. ``score_horizon`` (default 5 s) must be the episode length
    (the vector env sets it from ``max_episode_steps``). The default
    ``reward_mode="tracking"``:

    - ``reward_tracking = -reward_tracking_weight * min(sum_j mean((q_j - q_dj)^2) /
      tol_j^2, 10)`` over the step's physics steps (true state; ``tol = (0.05 rad,
      0.05 rad, 0.025 m)``);
    - ``reward_false_alarm = -100`` once, when accommodation engages before any fault
      has begun (including any engagement in a healthy episode). Under modelling
      uncertainty, accommodation also improves healthy tracking; the cost is set so
      that engaging without a fault still does not pay;
    - ``reward_delay = -10 * (seconds of this step during which a fault had begun and
      accommodation was not engaged)``;
    - ``reward_control = -0.01 * mean(action^2)`` (controller role).

    A diverged episode terminates with no penalty, so its remaining steps pay no
    tracking cost: a policy that diverges more often than another can have the better
    tracking return with the worse tracking (compare the RMSE and
    ``info["diverged"]``: the benchmark's RMSE columns and ``diverged`` per episode,
    docs/rl.md's controller tables).

    ## Starting State
    The arm starts on the reference at ``t = 0`` plus a uniform offset of up to
    ``initial_offset`` per joint (0.01 in ``paper``, 0.02 in ``randomized``); the
    observer starts at the measured velocity in the detection stage.

    ## Episode End
    - Truncation: ``max_episode_steps`` (500 steps = 5 s by default, via
      ``gymnasium.make``).
    - Termination: the simulation diverged (non-finite state or a joint speed above
      ``max_speed``); ``info["diverged"]`` is True. The observation is
      then the last finite one, never NaN.

    ## Arguments
    ```python
    import gymnasium as gym
    import scara_fault
    env = gym.make("ScaraFault-v0", role="supervisor", preset="randomized")
    ```

    | Parameter          | Type    | Default        | Description |
    |--------------------|---------|----------------|-------------|
    | ``role``           | str     | ``"supervisor"`` | ``"supervisor"``, ``"isolator"`` or ``"controller"`` |
    | ``preset``         | str     | ``"randomized"`` | ``"paper"``: exact model, no uncertainty, one abrupt viscous/Coulomb/actuator fault per episode; ``"randomized"``: ±5 % masses, ±2 % lengths, payload, friction, disturbance, noise, the whole fault library, 25 % healthy episodes |
    | ``render_mode``    | str     | ``None``       | ``"rgb_array"``: top view with residual and fault indicators (an ``(height, width, 3)`` uint8 array); ``"human"``: the same in a matplotlib window at real time (the ``plot`` extra) |
    | ``width``, ``height`` | int  | ``640``, ``480`` | frame size in pixels, in ``[16, 4096]`` |
    | ``isolator_action`` | str    | ``"multi_binary"`` | the isolator's action space: ``MultiBinary(3)`` or ``"multi_discrete"``, ``MultiDiscrete([2, 2, 2])`` (the same 0/1 actions, for RLlib, skrl and Tianshou, which refuse ``MultiBinary``; id ``ScaraFaultIsolatorMD-v0``) or ``"joint_set"``, ``Discrete(8)``: one categorical choice of the named joints, ``k``'s bit ``j`` naming joint ``j`` (0: none, i.e. keep monitoring before the first engagement; ``scara_fault.env.JOINT_SETS``) |
    | ``observation``    | str     | ``"diagnostic"`` | what the agent observes: ``"diagnostic"`` (the tables above), ``"measurements"`` (measured positions and velocities, the reference and the commanded torque: "RL alone") or ``"measurements_and_errors"`` (the same plus the tracking errors) |
    | ``ground_truth``   | bool    | ``False``      | every ground-truth and diagnostic key in ``info`` (section Info); else the reward terms only |
    | ``history``        | int     | ``1``          | observe the last ``history`` observations (in ``[1, 64]``), newest first: ``obs[:n]`` is the current one, so field lookups (``obs_slice``) and the analytic FTC work unchanged; memory for memory-free policies |
    | ``frame_skip``     | int     | ``10``         | physics steps per ``step`` |
    | ``dt``             | float   | ``0.001``      | physics step (s), in [1e-6, 0.01] |
    | ``threshold``      | str     | ``"adaptive"`` | which threshold raises the kernel's alarm (``info["alarm_time"]``; controller-role adaptation start): ``"adaptive"`` or ``"fixed"`` |
    | ``fixed_threshold``| float or 3 floats | ``0.02`` | fixed threshold (rad/s, rad/s, m/s) |
    | ``kp``, ``kd``     | float or 3 floats | ``100``, ``20`` | computed-torque gain magnitudes (the paper's ``Kp = -kp``) |
    | ``healthy_prob``   | float   | preset         | probability of a fault-free episode |
    | ``fault_kinds``    | list[str] | preset       | kinds to sample, from ``scara_fault.FAULT_KINDS`` |
    | ``**kernel_options`` |       |                | any other kernel setting (table below) |

    {kernel_options}

    Every argument is validated; a bad one raises ``ValueError`` (out of range, unknown
    name) or ``TypeError`` (wrong type) naming the parameter and its allowed range.

    ``reset(seed=..., options=...)`` accepts ``options={"faults": [...]}`` (a list of
    up to 4 fault dicts ``{"kind", "joint", "magnitude", "onset", "profile", ...}``;
    ``[]`` gives a healthy episode) and ``options={"healthy": bool}``; the plant,
    uncertainty and reference are still drawn from the seed.

    ## Info
    By default the five reward terms only (``reward_tracking``, ``reward_false_alarm``,
    ``reward_delay``, ``reward_control``, ``reward_score``: ``reward`` is their sum), as
    the vector env's default info and Gymnasium's MuJoCo envs: a cheap ``step``. With
    ``ground_truth=True`` every key below, the same keys and values as the vector env's
    info with ``ground_truth="all"``; ``env.unwrapped.ground_truth()`` returns them for
    the last step on demand either way.

    NumPy scalars and fixed-shape arrays only (vector wrappers, TorchRL and tree
    utilities stack them). The time of an event that has not happened is ``+inf``
    (``fault_onset`` of a healthy episode, ``alarm_time`` before any alarm, ...).
    ``faults`` is fixed-shape too: one row ``[kind, joint, magnitude, onset, profile]``
    per fault slot (codes index ``FAULT_KINDS`` / ``FAULT_PROFILES``; unused slots have
    kind -1); ``scara_fault.decode_faults(info["faults"])`` gives the fault dicts.

    ``reward_*`` terms, ``time``, ground truth (``healthy``, ``faults``,
    ``fault_onset``, ``fault_active``, ``fault_joints``, ``true_fault_torque``),
    detection (``alarm_time``: the first crossing of any residual, ``alarm_joints``,
    ``alarm_time_velocity``, ``alarm_time_torque``, ``alarm_time_kinematic``,
    ``alarm_time_fixed``, ``detection_delay``), isolation (``isolated_joint``: 0-2 or
    -1 while undecided, ``isolated_category``: 0 undecided, 1 actuator, 2 component,
    3 sensor (``scara_fault.ISOLATED_CATEGORIES``), ``isolation_time``,
    ``excluded_joints``), the residuals (``kinematic_residual``,
    ``kinematic_threshold``, ``torque_residual``, ``torque_threshold``), accommodation (``engaged``,
    ``engage_time``, ``false_alarm``, ``adapt_time``, ``h_estimate``,
    ``estimated_fault_torque``), the true ``q``, ``qd``, ``q_ref``, ``qd_ref``,
    ``position_error``, ``velocity_error``, ``residual``, ``threshold``, ``torque``,
    ``nominal_torque``, ``tracking_sq`` and ``diverged``.

    ## Version History
    - v0: initial release. Observation layout and detection semantics changed with
      the valid threshold, the kinematic and torque residuals and the isolation bank
      (benchmark suites ``-v2``). After 0.5.0 (unreleased) the default ``info`` holds
      the reward terms only (``ground_truth=True`` for every key); observations,
      rewards and episodes are unchanged.
    """

    # "human" (a matplotlib window) is declared only where matplotlib is installed:
    # Gymnasium's check_env makes and resets the env in every declared mode, and a bare
    # install must pass it.
    metadata: dict[str, Any] = {"render_modes": [*_HUMAN, "rgb_array"], "render_fps": 100}

    def __init__(
        self,
        role: Literal["supervisor", "isolator", "controller"] = "supervisor",
        preset: Literal["randomized", "paper"] = "randomized",
        render_mode: str | None = None,
        *,
        frame_skip: int = 10,
        dt: float = 1e-3,
        threshold: Literal["adaptive", "fixed"] = "adaptive",
        fixed_threshold: float | tuple[float, float, float] = 0.02,
        kp: float | tuple[float, float, float] = 100.0,
        kd: float | tuple[float, float, float] = 20.0,
        healthy_prob: float | None = None,
        fault_kinds: list[str] | None = None,
        width: int = 640,
        height: int = 480,
        history: int = 1,
        isolator_action: Literal["multi_binary", "multi_discrete", "joint_set"] = "multi_binary",
        observation: ObservationKind = "diagnostic",
        ground_truth: bool = False,
        **kernel_options: Any,
    ) -> None:
        check_role(role, preset)
        if not isinstance(ground_truth, (bool, np.bool_)):
            raise TypeError(f"ground_truth must be a bool, got {type(ground_truth).__name__}")
        self.ground_truth_in_info = bool(ground_truth)
        self.observation = check_observation(observation)
        self.isolator_action = check_isolator_action(isolator_action, role)
        self.history = check_count(history, "history", MAX_HISTORY)
        self._hist: np.ndarray | None = None
        for name, value in (("width", width), ("height", height)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise TypeError(f"{name} must be an int, got {type(value).__name__}")
            if not 16 <= value <= 4096:
                raise ValueError(f"{name} = {value} is out of range: must be an integer in [16, 4096] pixels")
        self.width, self.height = int(width), int(height)
        if render_mode == "human" and not _HUMAN:
            raise ImportError(
                "render_mode='human' needs matplotlib: pip install 'scara-fault[plot]' (or use 'rgb_array')"
            )
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode = {render_mode!r} is not supported: expected None or one of "
                f"{self.metadata['render_modes']}"
            )
        self._core = CoreEnv(
            role=role,
            preset=preset,
            frame_skip=frame_skip,
            dt=dt,
            threshold=threshold,
            fixed_threshold=fixed_threshold,
            kp=kp,
            kd=kd,
            healthy_prob=healthy_prob,
            fault_kinds=fault_kinds,
            observation=observation,
            **kernel_options,
        )
        self.role = role
        self.preset = preset
        self.render_mode = render_mode
        self.period = float(self._core.period)
        self.metadata = {**type(self).metadata, "render_fps": round(1.0 / self.period)}
        self.observation_space, self.action_space = make_spaces(
            role, int(self._core.obs_dim), self.history, self.isolator_action, self.observation
        )
        self._seeded = False
        self._viewer: Any = None

    # ------------------------------------------------------------------ API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            err = seed_error(seed)
            if err is not None:
                raise err
            seed = int(seed)
        faults, healthy = parse_options(options)
        super().reset(seed=seed)
        if seed is not None:
            core_seed: int | None = seed
        elif not self._seeded:
            core_seed = int(self.np_random.integers(0, 2**63 - 1))
        else:
            core_seed = None
        self._seeded = True
        obs = self._core.reset(seed=core_seed, faults=faults, healthy=healthy)
        if self.history > 1:
            self._hist = np.tile(obs, (self.history, 1))
            obs = self._hist.ravel().copy()
        info = self._step_info()
        if self.render_mode == "human":
            self.render()
        return obs, info

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        if self.isolator_action == "joint_set":
            action = joint_set_mask(action)
        obs, reward, terminated = self._core.step(action)
        if self._hist is not None:
            self._hist[1:] = self._hist[:-1]
            self._hist[0] = obs
            obs = self._hist.ravel().copy()
        info = self._step_info()
        if self.render_mode == "human":
            self.render()
        return obs, float(reward), bool(terminated), False, info

    def _step_info(self) -> dict[str, Any]:
        """The info ``reset`` and ``step`` return: every key with ``ground_truth=True``,
        else the reward terms."""
        return self._core.info() if self.ground_truth_in_info else self._core.reward_info()

    def ground_truth(self) -> dict[str, Any]:
        """Every info key of the last ``reset`` or ``step`` (what ``info`` holds with
        ``ground_truth=True``), on demand: the default ``info`` holds the reward terms
        only, which keeps ``step`` cheap. A new dict on every call."""
        return self._core.info()

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        from scara_fault.render import HumanViewer, render_frame

        frame = render_frame(self._core.info(), self._core.arm_lengths(), self.width, self.height)
        if self.render_mode == "rgb_array":
            return frame
        if self._viewer is None:
            self._viewer = HumanViewer(self.metadata["render_fps"])
        self._viewer.show(frame)
        return None

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_viewer"] = None  # a window is not part of the env's state
        return state

    def close(self) -> None:
        # The kernel is plain memory; only a human-mode window needs closing.
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None


def parse_options(
    options: dict[str, Any] | None, extra: tuple[str, ...] = ()
) -> tuple[list[dict[str, Any]] | None, bool | None]:
    if options is None:
        return None, None
    if not isinstance(options, dict):
        raise TypeError(f"options must be a dict, got {type(options).__name__}")
    allowed = (*_OPTION_KEYS, *extra)
    unknown = set(options) - set(allowed)
    if unknown:
        raise ValueError(f"unknown reset option(s) {sorted(unknown)}; allowed: {list(allowed)}")
    faults = options.get("faults")
    healthy = options.get("healthy")
    if healthy is not None and not isinstance(healthy, (bool, np.bool_)):
        raise TypeError(f"options['healthy'] must be a bool, got {type(healthy).__name__}")
    if faults is not None and healthy is not None and bool(healthy) == bool(faults):
        raise ValueError("options['healthy'] contradicts options['faults']")
    if faults is not None and not isinstance(faults, (list, tuple)):
        raise TypeError(f"options['faults'] must be a list of fault dicts, got {type(faults).__name__}")
    return (list(faults) if faults is not None else None), (None if healthy is None else bool(healthy))


def decode_faults(faults: Any) -> list[dict[str, Any]]:
    """``info["faults"]`` (rows ``[kind, joint, magnitude, onset, profile]``, unused rows
    with kind -1) as a list of fault dicts ``{"kind", "class", "joint", "magnitude",
    "onset", "profile"}``; also accepts a batch ``(..., MAX_FAULTS, 5)`` row by row."""
    a = np.asarray(faults, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 5:
        raise ValueError(f"faults must have shape (MAX_FAULTS, 5), got {a.shape}")
    out = []
    for kind, joint, magnitude, onset, profile in a:
        if kind < 0:
            continue
        name = FAULT_KINDS[int(kind)]
        out.append(
            {
                "kind": name,
                "class": FAULT_KIND_TABLE[name]["class"],
                "joint": int(joint),
                "magnitude": float(magnitude),
                "onset": float(onset),
                "profile": FAULT_PROFILES[int(profile)],
            }
        )
    return out


def check_onsets(faults: Any, horizon: float | None, key: str = "options['faults']") -> None:
    """Refuse a fault whose onset is at or after the episode's end (``horizon`` s): such
    an episode would be scored as faulty with a fault that never happens."""
    if horizon is None or not faults:
        return
    for i, f in enumerate(faults):
        onset = f.get("onset") if isinstance(f, dict) else None
        if isinstance(onset, (int, float, np.integer, np.floating)) and float(onset) >= horizon:
            raise ValueError(
                f"{key}[{i}]['onset'] = {float(onset)} s is out of range: the episode ends at {horizon:g} s "
                "(max_episode_steps x period); a fault must begin before the end"
            )


def check_role(role: Any, preset: Any) -> None:
    """TypeError/ValueError naming ``role`` or ``preset`` before the kernel sees them."""
    for name, value, allowed in (
        ("role", role, ROLES),
        ("preset", preset, ("randomized", "paper")),
    ):
        if not isinstance(value, str):
            raise TypeError(f"{name} must be a str, one of {list(allowed)}; got {type(value).__name__} {value!r}")
        if value not in allowed:
            raise ValueError(f"{name} = {value!r} is not one of {list(allowed)}")


def kernel_options_table() -> str:
    """A Markdown table of every kernel setting, its default and its meaning, generated
    from the kernel's config table (``_core.CONFIG_TABLE``)."""
    rows = ["| Kernel option | Default | Description |", "|---|---|---|"]
    for key, default, from_preset, doc in CONFIG_TABLE:
        shown = f"``{default}``" + (" (``randomized``; the preset's)" if from_preset else "")
        rows.append(f"| ``{key}`` | {shown} | {doc} |")
    return "\n".join(rows)


def _observation_tables(observation: str = "diagnostic") -> str:
    parts = []
    for role in ROLES:
        table = obs_table(role, observation).replace("\n", "\n    ")
        parts.append(f'``role="{role}"``:\n\n    {table}')
    return "\n\n    ".join(parts)


if ScaraFaultEnv.__doc__ is not None:
    ScaraFaultEnv.__doc__ = (
        ScaraFaultEnv.__doc__.replace("{observation_tables}", _observation_tables())
        .replace("{measurement_tables}", _observation_tables("measurements"))
        .replace("{kernel_options}", kernel_options_table().replace("\n", "\n    "))
    )
