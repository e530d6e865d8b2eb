"""Roles and observation layouts, derived from the kernel's one table (``_core.ROLES``).

Every role's observation is a sequence of named fields (``residual``, ``threshold``,
``torque_residual``, ...), most of them one entry per joint, and every role has one
action space. Spaces, per-entry names, the docstring tables and the policies' lookups
all come from here, so a field added in the kernel (``src/obs.rs``) or a role added
there (``src/role.rs``) appears everywhere without another edit.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Any, Literal, cast

import numpy as np

from scara_fault._core import OBS_BOUND
from scara_fault._core import ROLES as _ROLES

__all__ = [
    "OBSERVATIONS",
    "ObsField",
    "ObservationKind",
    "ROLES",
    "SUPERVISING_ROLES",
    "action_space_spec",
    "check_observation",
    "obs_fields",
    "obs_slice",
    "obs_names",
    "obs_bounds",
    "obs_table",
]

#: The roles, in the kernel's order.
ROLES: tuple[str, ...] = tuple(_ROLES)
#: The roles whose agent decides when (and where) accommodation engages: the benchmark
#: scores them and they may take ``reward_mode="score"`` (the kernel's role table).
SUPERVISING_ROLES: tuple[str, ...] = tuple(r for r in _ROLES if _ROLES[r]["supervising"])
#: What an agent may observe (config key ``observation``): ``"diagnostic"`` (the
#: default: the observer's residuals, thresholds and the isolation bank's diagnosis,
#: which the analytic FTC reads) or ``"measurements"`` (measured positions and
#: velocities, the reference and the commanded torque only: "RL alone") or
#: ``"measurements_and_errors"`` (the same plus the tracking errors).
OBSERVATIONS: tuple[str, ...] = tuple(next(iter(_ROLES.values()))["observations"])
#: The type of an ``observation`` argument.
ObservationKind = Literal["diagnostic", "measurements", "measurements_and_errors"]
_JOINTS = ("q1", "q2", "q3")
# Fields whose entries are never negative, and 0/1 flags.
_NON_NEGATIVE = {"threshold", "kinematic_threshold", "torque_threshold"}
_NON_NEGATIVE_PREFIX = ("peak_",)
_FLAGS_UNIT = "0/1"


@dataclass(frozen=True)
class ObsField:
    """One named block of an observation: entries ``start:stop``."""

    name: str
    start: int
    stop: int
    unit: str
    doc: str

    @property
    def slice(self) -> slice:
        return slice(self.start, self.stop)


def _check_role(role: str) -> str:
    if role not in _ROLES:
        raise ValueError(f"role = {role!r}: expected one of {list(ROLES)}")
    return role


def check_observation(observation: object) -> ObservationKind:
    """``observation`` checked: one of :data:`OBSERVATIONS`."""
    if not isinstance(observation, str) or observation not in OBSERVATIONS:
        raise ValueError(f"observation = {observation!r}: expected one of {list(OBSERVATIONS)}")
    return cast(ObservationKind, observation)


@cache
def obs_fields(role: str, observation: str = "diagnostic") -> tuple[ObsField, ...]:
    """The fields of ``role``'s observation (of kind ``observation``), in order."""
    rows = _ROLES[_check_role(role)]["observations"][check_observation(observation)]
    return tuple(ObsField(*row) for row in rows)


@cache
def _by_name(role: str, observation: str) -> dict[str, ObsField]:
    return {f.name: f for f in obs_fields(role, observation)}


def obs_slice(role: str, name: str, observation: str = "diagnostic") -> slice | int:
    """Where field ``name`` sits in ``role``'s observation (an int for a single entry)."""
    f = _by_name(role, observation).get(name)
    if f is None:
        raise KeyError(
            f"role {role!r} has no observation field {name!r} in its {observation!r} observation; "
            f"fields: {list(_by_name(role, observation))}"
        )
    return f.start if f.stop - f.start == 1 else f.slice


@cache
def obs_names(role: str, observation: str = "diagnostic") -> tuple[str, ...]:
    """One name per entry: ``residual_q1``, ..., ``engaged``."""
    out: list[str] = []
    for f in obs_fields(role, observation):
        n = f.stop - f.start
        out.extend([f.name] if n == 1 else [f"{f.name}_{j}" for j in _JOINTS[:n]])
    return tuple(out)


def obs_bounds(role: str, observation: str = "diagnostic") -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` of ``role``'s observation space."""
    n = obs_fields(role, observation)[-1].stop
    low = np.full(n, -OBS_BOUND)
    high = np.full(n, OBS_BOUND)
    for f in obs_fields(role, observation):
        if f.unit == _FLAGS_UNIT:
            low[f.slice], high[f.slice] = 0.0, 1.0
        elif f.name in _NON_NEGATIVE or f.name.startswith(_NON_NEGATIVE_PREFIX):
            low[f.slice] = 0.0
    return low, high


def obs_table(role: str, observation: str = "diagnostic") -> str:
    """A Markdown table of ``role``'s observation (for docstrings and docs)."""
    rows = ["| Num | Field | Per joint q1, q2, q3 | Unit |", "|---|---|---|---|"]
    for f in obs_fields(role, observation):
        num = str(f.start) if f.stop - f.start == 1 else f"{f.start}-{f.stop - 1}"
        rows.append(f"| {num} | ``{f.name}`` | {f.doc} | {f.unit} |")
    return "\n".join(rows)


def action_space_spec(role: str) -> dict[str, Any]:
    """The kernel's description of ``role``'s action space: ``kind`` (Gymnasium's class
    name) and its arguments (``n``; or ``low``, ``high``, ``shape``), ``allowed``."""
    return dict(_ROLES[_check_role(role)]["action_space"])
