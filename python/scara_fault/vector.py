"""``ScaraFaultVectorEnv``: N sub-envs in the Rust kernel, one FFI call per step."""

from __future__ import annotations

import os
from typing import Any, Literal

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from scara_fault._core import INFO_FIELDS, MAX_ENVS, REWARD_TERMS, TRUTH_FIELDS, CoreBatch
from scara_fault.env import (
    MAX_HISTORY,
    check_count,
    check_isolator_action,
    check_onsets,
    check_role,
    joint_set_mask,
    make_spaces,
    parse_options,
    seed_error,
)
from scara_fault.layout import ObservationKind, check_observation

__all__ = ["ScaraFaultVectorEnv"]

_TERMS: tuple[str, ...] = tuple(REWARD_TERMS)


def _info_columns() -> tuple[tuple[str, int, int, tuple[int, ...], str], ...]:
    """Every info key's columns in ``CoreBatch.write_info``'s rows: ``(name, start,
    stop, shape, kind)`` in ``INFO_FIELDS`` order (the single env's info table)."""
    cols, at = [], 0
    for name, kind, shape, _batch, _doc in INFO_FIELDS:
        n = int(np.prod(shape)) if shape else 1
        cols.append((name, at, at + n, tuple(shape), kind))
        at += n
    return tuple(cols)


_INFO_COLS = _info_columns()
_INFO_LEN = _INFO_COLS[-1][2]
# The kernel's ground-truth columns by name (``_core.TRUTH_FIELDS``: name, first and
# last column, kind); flags become booleans and ints int64, as in the single env.
_TRUTH: tuple[tuple[str, slice | int, str], ...] = tuple(
    (name, start if stop - start == 1 else slice(start, stop), kind) for name, start, stop, kind in TRUTH_FIELDS
)
_MODES = {
    AutoresetMode.NEXT_STEP: "next_step",
    AutoresetMode.SAME_STEP: "same_step",
    AutoresetMode.DISABLED: "disabled",
}


def _available_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


MAX_THREADS = 1024
MAX_EPISODE_STEPS = 10**9


def _other_thread(exc: RuntimeError) -> None:
    """Raise a RuntimeError that says what PyO3's "Already borrowed" means here."""
    if "already borrowed" in str(exc).lower():
        raise RuntimeError(
            "this ScaraFaultVectorEnv is being stepped or reset by another thread; one vector env serves "
            "one thread at a time (give each thread its own env)"
        ) from exc


class ScaraFaultVectorEnv(VectorEnv):
    r"""``num_envs`` copies of ``ScaraFault-v0`` stepped natively in the Rust kernel.

    Returned by ``gymnasium.make_vec("ScaraFault-v0", num_envs=N)``. Every sub-env is
    bit-identical to a single ``ScaraFault-v0`` with the same seed and actions, for any
    thread count. One call steps all sub-envs with the GIL released, on persistent
    worker threads (a serial path below 32 envs), writing into preallocated buffers.

    One vector env serves one Python thread at a time: a second thread calling
    ``step`` or ``reset`` while the first is inside one gets a ``RuntimeError`` saying
    so (give each thread its own env; the kernel already uses every core).

    It pickles and deep-copies mid-run (the kernel's sealed state of every sub-env, its
    configuration and pending autoreset, the observation history, the seeding
    generator): the copy continues bit for bit, on threads of its own. A batch that
    refuses to step (after a panic or a failed reset) refuses to pickle until reset.

    ## Arguments
    | Parameter | Type | Default | Description |
    |---|---|---|---|
    | ``num_envs`` | int | 1 | number of sub-envs, >= 1 |
    | ``role``, ``preset`` and every ``ScaraFault-v0`` argument | | | as for the single env |
    | ``max_episode_steps`` | int or None | 500 | native truncation (None: never) |
    | ``autoreset_mode`` | ``AutoresetMode`` or str | ``NEXT_STEP`` | also ``SAME_STEP`` and ``DISABLED`` |
    | ``num_threads`` | int or None | available cores | worker threads, capped at ``num_envs`` |
    | ``ground_truth`` | bool or str | False | ground truth in ``info`` every step (``"all"``: every info key) |
    | ``history`` | int | 1 | observe the last ``history`` observations, newest first (as the single env) |
    | ``isolator_action`` | str | ``"multi_binary"`` | or ``"multi_discrete"``, ``"joint_set"`` (as the single env) |
    | ``observation`` | str | ``"diagnostic"`` | or ``"measurements"`` ("RL alone", as the single env) |
    | ``copy`` | bool | True | return copies of the internal buffers (False: views, overwritten by the next call) |

    ## Reset
    ``reset(seed=s)`` seeds sub-env ``i`` with ``s + i``; ``seed`` may also be a list of
    ``num_envs`` ints. ``options``: ``reset_mask`` (bool array, resets a subset),
    ``faults`` and ``healthy`` (as for the single env, applied to every reset sub-env),
    ``faults_per_env`` (``num_envs`` entries, each ``None`` = sampled or a list of fault
    dicts, ``[]`` = healthy).

    ## Info
    A dict of arrays, each with its boolean ``_key`` mask: the five reward terms of ``REWARD_TERMS`` (masked
    out for sub-envs that were autoreset in this call); with ``ground_truth=True`` also
    the ground truth, under the same keys and with the same values as the single env's
    info (``fault_active``, ``fault_onset``, ``alarm_time``, ``alarm_time_velocity`` /
    ``_torque`` / ``_kinematic``, ``engage_time``, ``engaged``, ``engaged_joints``,
    ``fault_joints``, ``time``, ``true_fault_torque``, ``estimated_fault_torque``,
    ``tracking_sq``, ``isolated_joint``, ``isolated_category``, ``isolation_time``,
    ``diverged``; event times ``+inf`` until they happen). With ``ground_truth="all"``
    the info holds every key of the single env's info (its reward terms,
    ``false_alarm``, ``faults``, ``healthy``, the residuals, thresholds, states and
    references...), each an array over the sub-envs of that key's values: the same
    keys and values as ``ScaraFault-v0`` stepped alone. ``ground_truth()`` returns the
    truth keys on demand. With ``SAME_STEP``, ``final_obs`` (object array) and
    ``final_info`` appear when an episode ended.
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        role: Literal["supervisor", "isolator", "controller"] = "supervisor",
        preset: Literal["randomized", "paper"] = "randomized",
        *,
        max_episode_steps: int | None = 500,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        num_threads: int | None = None,
        ground_truth: bool | Literal["all"] = False,
        copy: bool = True,
        render_mode: str | None = None,
        history: int = 1,
        isolator_action: Literal["multi_binary", "multi_discrete", "joint_set"] = "multi_binary",
        observation: ObservationKind = "diagnostic",
        **kernel_options: Any,
    ) -> None:
        check_role(role, preset)
        self.observation = check_observation(observation)
        kernel_options = {**kernel_options, "observation": observation}
        self.isolator_action = check_isolator_action(isolator_action, role)
        self.history = check_count(history, "history", MAX_HISTORY)
        num_envs = check_count(num_envs, "num_envs", MAX_ENVS)
        threads = _available_cores() if num_threads is None else check_count(num_threads, "num_threads", MAX_THREADS)
        if max_episode_steps is not None:
            max_episode_steps = check_count(max_episode_steps, "max_episode_steps", MAX_EPISODE_STEPS, " (or None)")
        by_name = {name: m for m, name in _MODES.items()}
        try:
            mode = by_name[autoreset_mode] if autoreset_mode in by_name else AutoresetMode(autoreset_mode)
        except ValueError:
            allowed = [*by_name, *(m.value for m in AutoresetMode)]
            raise ValueError(f"autoreset_mode = {autoreset_mode!r} is not one of {allowed}") from None
        if render_mode is not None:
            raise ValueError(f"render_mode = {render_mode!r}: the vector env does not render (use ScaraFault-v0)")
        if kernel_options.get("reward_mode") == "score" and max_episode_steps and "score_horizon" not in kernel_options:
            # The score mode spreads a healthy episode's 100 over the episode: this one's.
            probe = CoreBatch(1, 1, 0, "disabled", role=role, preset=preset, **kernel_options)
            kernel_options = {**kernel_options, "score_horizon": max_episode_steps * float(probe.period)}
        self._core = CoreBatch(
            num_envs, threads, max_episode_steps or 0, _MODES[mode], role=role, preset=preset, **kernel_options
        )
        self.num_envs = num_envs
        self.role = role
        self._horizon = None if not max_episode_steps else max_episode_steps * float(self._core.period)
        self.num_threads = int(self._core.threads)
        self.copy = bool(copy)
        if ground_truth not in (True, False, "all") or isinstance(ground_truth, (np.ndarray, list)):
            raise ValueError(f"ground_truth = {ground_truth!r}: expected True, False or 'all'")
        self.ground_truth_in_info = bool(ground_truth)
        # Every info key (ground_truth="all"): written on demand into this buffer.
        self._info_all = np.zeros((num_envs, _INFO_LEN)) if ground_truth == "all" else None
        self.render_mode = None
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        d = int(self._core.obs_dim)
        self.single_observation_space, self.single_action_space = make_spaces(
            role, d, self.history, self.isolator_action, self.observation
        )
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        n = num_envs
        self._bind_views()
        self._core.set_truth_every_step(self.ground_truth_in_info and self._info_all is None)
        self._all = np.ones(n, dtype=np.bool_)
        # The last ``history`` observations per sub-env, newest first (history = 1: none).
        self._hist = np.zeros((n, self.history, d)) if self.history > 1 else None
        self._seeded = False
        self._closed = False

    # ------------------------------------------------------------------ API
    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        faults, healthy = parse_options(options, extra=("reset_mask", "faults_per_env"))
        per_env = None if options is None else options.get("faults_per_env")
        if per_env is not None:
            if faults is not None:
                raise ValueError("give options['faults'] or options['faults_per_env'], not both")
            if not isinstance(per_env, (list, tuple)) or len(per_env) != self.num_envs:
                raise ValueError(f"options['faults_per_env'] must be a list of num_envs = {self.num_envs} entries")
            per_env = [None if f is None else list(f) for f in per_env]
            for i, f in enumerate(per_env):
                check_onsets(f, self._horizon, f"options['faults_per_env'][{i}]")
        check_onsets(faults, self._horizon)
        mask = None
        if options is not None and options.get("reset_mask") is not None:
            mask = np.asarray(options["reset_mask"])
            if mask.dtype != np.bool_ or mask.shape != (self.num_envs,):
                raise ValueError(
                    f"options['reset_mask'] must be a bool array of shape ({self.num_envs},), "
                    f"got {mask.dtype} {mask.shape}"
                )
        seeds = self._seeds(seed)
        # Gymnasium's seeding takes a Python int only; a NumPy integer is one too here.
        super().reset(seed=int(seed) if isinstance(seed, (int, np.integer)) else None)
        if seeds is None and not self._seeded:
            base = int(self.np_random.integers(0, 2**63 - 1))
            seeds = np.arange(self.num_envs, dtype=np.uint64) + np.uint64(base)
        if mask is None:
            self._seeded = True
        try:
            self._core.reset(seeds=seeds, mask=mask, faults=faults, healthy=healthy, faults_per_env=per_env)
        except RuntimeError as exc:
            _other_thread(exc)
            raise
        if self._hist is not None:  # a reset sub-env's history is its first observation
            rows = self._all if mask is None else mask
            self._hist[rows] = self._obs[rows][:, None, :]
        info: dict[str, Any] = {}
        if self._info_all is not None:
            self._add_all(info, np.zeros(self.num_envs, dtype=np.bool_), terms=None)
        elif self.ground_truth_in_info:
            self._add_truth(info)
        obs = self._stacked()
        return (obs.copy() if self.copy else obs), info

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self.isolator_action == "joint_set":
            actions = joint_set_mask(actions, "actions")
        try:
            self._core.step(actions)
        except RuntimeError as exc:
            _other_thread(exc)
            raise
        truth = self.ground_truth_in_info
        c = self.copy
        terms = self._terms.copy() if c else self._terms
        reset = self._reset.copy() if c else self._reset
        mode = self.metadata["autoreset_mode"]
        mask = ~reset if mode == AutoresetMode.NEXT_STEP else self._all
        info: dict[str, Any] = {}
        for k, name in enumerate(_TERMS):
            info[name] = terms[:, k]
            info["_" + name] = mask
        hist = self._hist
        if mode == AutoresetMode.SAME_STEP and reset.any():
            final = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(reset):
                last = self._final_obs[i]
                final[i] = last.copy() if hist is None else np.concatenate([last, hist[i, :-1].ravel()])
            info["final_obs"] = final
            info["_final_obs"] = reset
            info["final_info"] = {name: terms[:, k] for k, name in enumerate(_TERMS)}
            info["final_info"].update({"_" + name: reset for name in _TERMS})
            info["_final_info"] = reset
        if hist is not None:
            hist[:, 1:] = hist[:, :-1]
            hist[:, 0] = self._obs
            if reset.any():  # the first observation of a new episode fills its history
                hist[reset] = self._obs[reset][:, None, :]
        if self._info_all is not None:
            self._add_all(info, self._false_alarm.copy(), terms)
        elif truth:
            self._add_truth(info, fetch=False)
        obs = self._stacked()
        if c:
            return obs.copy(), self._rew.copy(), self._term.copy(), self._trunc.copy(), info
        return obs, self._rew, self._term, self._trunc, info

    def _stacked(self) -> np.ndarray:
        """The observation as returned: the kernel's, or ``history`` of them newest first."""
        return self._obs if self._hist is None else self._hist.reshape(self.num_envs, -1)

    def configure(self, configs: list[dict[str, Any] | None]) -> None:
        """Give each sub-env its own configuration from its next reset on: ``num_envs``
        entries, each ``None`` (keep) or a dict of ``ScaraFault-v0`` keyword arguments
        (the role must stay the same; ``observation`` is the vector env's unless an entry
        names it, and must stay the same too). Validated before anything changes hands;
        a bad entry raises a ValueError/TypeError naming ``configs[i]``."""
        if not isinstance(configs, (list, tuple)):
            raise TypeError(
                f"configs must be a list of num_envs = {self.num_envs} entries, got {type(configs).__name__}"
            )
        self._core.configure([{"observation": self.observation, **c} if isinstance(c, dict) else c for c in configs])

    # The part of Gymnasium's vector API that reads sub-env attributes (SyncVectorEnv's
    # call / get_attr / set_attr; skrl renders through call("render")). The sub-envs
    # are native, so what can be read is what every sub-env shares.
    _SHARED_ATTRS = (
        "observation_space",
        "action_space",
        "render_mode",
        "role",
        "history",
        "isolator_action",
        "observation",
    )

    def get_attr(self, name: str) -> tuple[Any, ...]:
        """``name`` of every sub-env, as Gymnasium's ``SyncVectorEnv.get_attr``: one of
        the attributes every sub-env shares (``observation_space`` and ``action_space``
        are the single-env spaces); another name raises AttributeError naming them."""
        if name not in self._SHARED_ATTRS:
            raise AttributeError(
                f"ScaraFaultVectorEnv.get_attr({name!r}): its sub-envs are native, and the attributes they share "
                f"are {list(self._SHARED_ATTRS)}"
            )
        value = getattr(self, f"single_{name}" if name in ("observation_space", "action_space") else name)
        return tuple(value for _ in range(self.num_envs))

    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        """Gymnasium's ``SyncVectorEnv.call``: ``call("render")`` gives one ``None`` per
        sub-env (they render nothing: a vector env has no render mode; render a single
        ``ScaraFault-v0``); any other name is read as :meth:`get_attr` reads it."""
        if name == "render":
            return tuple(None for _ in range(self.num_envs))
        return self.get_attr(name)

    def set_attr(self, name: str, values: Any) -> None:
        """Refused with a message: the sub-envs are native; :meth:`configure` gives each
        its own settings from its next reset."""
        raise AttributeError(
            f"ScaraFaultVectorEnv.set_attr({name!r}, ...): the sub-envs are native; give each its own "
            "settings with configure([...]) (used from its next reset)"
        )

    def ground_truth(self) -> dict[str, np.ndarray]:
        """The ground truth of every sub-env now (not part of the hot path)."""
        out: dict[str, Any] = {}
        self._add_truth(out)
        return {k: v for k, v in out.items() if not k.startswith("_")}

    # ------------------------------------------------------------ pickling
    # The output buffers are views into the kernel's memory: they are rebound, not
    # copied. A pickle holds the kernel's sealed state (every sub-env, its
    # configuration and pending autoreset), the observation history and the seeding
    # generator, so an unpickled env continues bit for bit (on its own threads).
    _VIEWS = ("_obs", "_final_obs", "_rew", "_term", "_trunc", "_terms", "_reset", "_truth", "_false_alarm")

    def __getstate__(self) -> dict[str, Any]:
        state = {k: v for k, v in self.__dict__.items() if k not in ("_core", *self._VIEWS)}
        state["_core_state"] = self._core._state()
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        state = dict(state)
        core = CoreBatch._from_state(state.pop("_core_state"), int(state["num_threads"]))
        self.__dict__.update(state)
        self._core = core
        self.num_threads = int(core.threads)
        self._bind_views()

    def _bind_views(self) -> None:
        """The kernel's output buffers, bound once (read-only views, written in place)."""
        out = self._core.outputs()
        self._obs, self._final_obs, self._rew = out["obs"], out["final_obs"], out["reward"]
        self._term, self._trunc, self._terms = out["terminated"], out["truncated"], out["terms"]
        self._reset, self._truth, self._false_alarm = out["reset"], out["truth"], out["false_alarm"]

    def close_extras(self, **kwargs: Any) -> None:
        self._closed = True

    # --------------------------------------------------------------- helpers
    def _seeds(self, seed: Any) -> np.ndarray | None:
        if seed is None:
            return None
        if isinstance(seed, (list, tuple, np.ndarray)):
            if len(seed) != self.num_envs:
                raise ValueError(f"seed has {len(seed)} entries, expected num_envs = {self.num_envs}")
            for i, s in enumerate(seed):
                err = seed_error(s, f"seed[{i}]")
                if err is not None:
                    raise err
            return np.asarray([int(s) for s in seed], dtype=np.uint64)
        err = seed_error(seed)
        if err is not None:
            raise err
        if int(seed) + self.num_envs > 2**64:
            raise ValueError(f"seed = {seed} is out of range: seed + num_envs must be <= 2**64")
        return np.arange(self.num_envs, dtype=np.uint64) + np.uint64(seed)

    @property
    def autoreset_mode(self) -> AutoresetMode:
        """The autoreset mode (as Gymnasium's own vector envs expose it)."""
        return self.metadata["autoreset_mode"]

    def _add_all(self, info: dict[str, Any], false_alarm: np.ndarray, terms: np.ndarray | None) -> None:
        """``ground_truth="all"``: every key of the single env's info (the reward terms
        of ``terms``, zeros after a reset, then ``false_alarm`` and the info table)."""
        buf = self._info_all
        assert buf is not None
        self._core.write_info(buf)
        if terms is None:
            for name in _TERMS:  # a reset's info: no step, no reward
                info[name] = np.zeros(self.num_envs)
                info["_" + name] = self._all
        info["false_alarm"] = false_alarm
        for name, start, stop, shape, kind in _INFO_COLS:
            v = buf[:, start:stop].reshape((self.num_envs, *shape)) if shape else buf[:, start].copy()
            info[name] = v > 0.5 if kind == "flag" else v.astype(np.int64) if kind == "int" else v.copy()
        self._mask_all(info)

    def _mask_all(self, info: dict[str, Any]) -> None:
        """Every key of ``info`` but the reward terms (masked by the step) and the final
        entries gets its ``_key`` mask: all sub-envs."""
        for name in list(info):
            if not name.startswith("_") and name not in _TERMS and name not in ("final_obs", "final_info"):
                info["_" + name] = self._all

    def _add_truth(self, info: dict[str, Any], fetch: bool = True, truth: np.ndarray | None = None) -> None:
        """Add the ground truth to ``info``: the kernel's truth buffer (refreshed first
        with ``fetch``), or ``truth``, a buffer of the same shape."""
        if truth is not None:
            t = truth
        else:
            if fetch:
                self._core.refresh_truth()
            t = self._truth.copy() if self.copy else self._truth
        for name, cols, kind in _TRUTH:
            v = t[:, cols]
            info[name] = v > 0.5 if kind == "flag" else v.astype(np.int64) if kind == "int" else v
        self._mask_all(info)
