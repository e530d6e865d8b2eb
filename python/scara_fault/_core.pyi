"""Type stubs for the native kernel module ``scara_fault._core`` (private)."""

from typing import Any, final

import numpy as np
import numpy.typing as npt
from typing_extensions import Self

__all__ = [
    "CONFIG_KEYS",
    "CONTROLLER_OBS",
    "ENV_SIZE_BYTES",
    "FAULT_CLASSES",
    "FAULT_KINDS",
    "FAULT_MAGNITUDES",
    "FAULT_PROFILES",
    "FAULT_SIGNED",
    "ISOLATED_CATEGORIES",
    "ISOLATOR_OBS",
    "MAX_ENVS",
    "MAX_FAULTS",
    "MAX_OBS",
    "OBS_BOUND",
    "OBS_FIELDS",
    "PRESETS",
    "SUPERVISOR_OBS",
    "TRUTH_COLUMNS",
    "CoreBatch",
    "CoreEnv",
    "ScaraArm",
    "__version__",
    "bench_physics",
]

__version__: str
SUPERVISOR_OBS: int
CONTROLLER_OBS: int
ISOLATOR_OBS: int
OBS_BOUND: float
MAX_FAULTS: int
FAULT_KINDS: list[str]
FAULT_PROFILES: list[str]
#: The kinds whose magnitude takes either sign (the samplers flip it at random).
FAULT_SIGNED: list[str]
FAULT_MAGNITUDES: dict[str, tuple[float, float]]
PRESETS: list[str]
TRUTH_COLUMNS: list[str]
ENV_SIZE_BYTES: int
MAX_ENVS: int
CONFIG_KEYS: list[str]
ISOLATED_CATEGORIES: list[str]
FAULT_CLASSES: dict[str, str]
MAX_OBS: int
#: Per role: ``(name, start, stop, unit, description)`` of every observation field.
OBS_FIELDS: dict[str, list[tuple[str, int, int, str, str]]]

_Vec = npt.ArrayLike

def bench_physics(kind: str, steps: int) -> float:
    """Kernel physics steps per second on one thread (``plant``, ``detecting``, ``accommodating``)."""

@final
class ScaraArm:
    """Rigid-body dynamics of the RRP SCARA arm; keywords default to the paper's values."""

    def __new__(
        cls,
        *,
        l1: float = 1.0,
        l2: float = 0.8,
        l3: float = 0.6,
        m1: float = 1.0,
        m2: float = 0.8,
        m3: float = 0.5,
        g: float = 9.8,
    ) -> Self: ...
    def mass_matrix(self, q: _Vec) -> npt.NDArray[np.float64]:
        """``M(q)``, shape (3, 3)."""
    def coriolis(self, q: _Vec, qd: _Vec) -> npt.NDArray[np.float64]:
        """``V(q, q')``, shape (3,)."""
    def gravity(self, q: _Vec) -> npt.NDArray[np.float64]:
        """``G(q) = [0, 0, -m3 g]``, shape (3,)."""
    def forward_dynamics(self, q: _Vec, qd: _Vec, tau: _Vec) -> npt.NDArray[np.float64]:
        """``q'' = M^-1 (tau - V - G)``, shape (3,)."""
    def energy(self, q: _Vec, qd: _Vec) -> float:
        """``1/2 q'^T M q' - m3 g q3``."""
    def params(self) -> dict[str, float]: ...

@final
class CoreEnv:
    """One kernel environment (use ``scara_fault.ScaraFaultEnv``)."""

    def __new__(cls, **config: Any) -> Self: ...
    @property
    def obs_dim(self) -> int: ...
    @property
    def role(self) -> str: ...
    @property
    def period(self) -> float: ...
    @property
    def fixed_threshold(self) -> list[float]: ...
    @property
    def action_scale(self) -> list[float]: ...
    def reset(
        self,
        seed: int | None = None,
        faults: list[dict[str, Any]] | None = None,
        healthy: bool | None = None,
    ) -> npt.NDArray[np.float64]: ...
    def step_supervisor(self, engage: bool) -> tuple[npt.NDArray[np.float64], float, bool]: ...
    def step_controller(self, action: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.float64], float, bool]: ...
    def step_isolator(self, joints: list[bool]) -> tuple[npt.NDArray[np.float64], float, bool]: ...
    def info(self) -> dict[str, Any]: ...
    def arm_lengths(self) -> tuple[float, float, float]: ...
    def coupling_bound(self) -> list[list[float]]:
        """``Ē >= |(M_n - M_t) M_t^-1|`` over the uncertainty box at the current state."""
    @staticmethod
    def _from_state(state: bytes) -> CoreEnv: ...
    def __reduce__(self) -> tuple[Any, tuple[bytes]]: ...

@final
class CoreBatch:
    """Many kernel environments stepped in one call (use ``scara_fault.ScaraFaultVectorEnv``)."""

    def __new__(
        cls, num_envs: int, num_threads: int, max_episode_steps: int, autoreset: str, **config: Any
    ) -> Self: ...
    @property
    def obs_dim(self) -> int: ...
    @property
    def period(self) -> float: ...
    @property
    def threads(self) -> int: ...
    @property
    def role(self) -> str: ...
    @property
    def fixed_threshold(self) -> list[float]: ...
    @property
    def action_scale(self) -> list[float]: ...
    def reset(
        self,
        obs: npt.NDArray[np.float64],
        seeds: npt.NDArray[np.uint64] | None = None,
        mask: npt.NDArray[np.bool_] | None = None,
        faults: list[dict[str, Any]] | None = None,
        healthy: bool | None = None,
        faults_per_env: list[list[dict[str, Any]] | None] | None = None,
    ) -> None: ...
    def step(
        self,
        actions: npt.NDArray[np.int64] | npt.NDArray[np.float64],
        obs: npt.NDArray[np.float64],
        reward: npt.NDArray[np.float64],
        terminated: npt.NDArray[np.bool_],
        truncated: npt.NDArray[np.bool_],
        terms: npt.NDArray[np.float64],
        reset: npt.NDArray[np.bool_],
        final_obs: npt.NDArray[np.float64],
        truth: npt.NDArray[np.float64] | None = None,
    ) -> None: ...
    def truth(self, out: npt.NDArray[np.float64]) -> None: ...
    def configure(self, configs: list[dict[str, Any] | None]) -> None: ...
    def _debug_panic_next_step(self, i: int) -> None: ...
