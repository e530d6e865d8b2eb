"""Type stubs for the native kernel module ``scara_fault._core`` (private)."""

from typing import Any, final

import numpy as np
import numpy.typing as npt
from typing_extensions import Self

__all__ = [
    "BUILD",
    "CONFIG_KEYS",
    "CONFIG_KINDS",
    "CONFIG_TABLE",
    "ENV_SIZE_BYTES",
    "FAULT_KINDS",
    "FAULT_KIND_TABLE",
    "FAULT_PROFILES",
    "INFO_FIELDS",
    "ISOLATED_CATEGORIES",
    "MAX_ENVS",
    "MAX_FAULTS",
    "MAX_POLICIES",
    "OBS_BOUND",
    "OUTPUTS",
    "PRESETS",
    "REWARD_TERMS",
    "ROLES",
    "TRUTH_FIELDS",
    "CoreBatch",
    "CoreEnv",
    "ScaraArm",
    "__version__",
    "bench_physics",
    "bench_stages",
    "fault_magnitude",
]

__version__: str
BUILD: str
"""The commit checked out when the kernel was built (``git rev-parse --short=12 HEAD``), or "unknown"."""
OBS_BOUND: float
MAX_FAULTS: int
FAULT_KINDS: list[str]
FAULT_PROFILES: list[str]
#: Per fault kind (code order): ``code``, ``class``, ``sample`` and ``valid`` magnitude
#: ranges, ``signed`` (the samplers flip the sign at random), ``scaled`` (False: the
#: magnitude is a fixed 1) and ``unit``.
FAULT_KIND_TABLE: dict[str, dict[str, Any]]
PRESETS: list[str]
#: Per info key: ``(name, kind, shape, batch, description)``; kind is ``float``,
#: ``flag`` or ``int``; ``batch`` marks the vector env's ground-truth columns.
INFO_FIELDS: list[tuple[str, str, tuple[int, ...], bool, str]]
#: Per ground-truth key of the vector env: ``(name, start, stop, kind)`` columns.
TRUTH_FIELDS: list[tuple[str, int, int, str]]
#: The names of the vector env's output buffers (``CoreBatch.outputs()``).
OUTPUTS: list[str]
#: The reward terms in ``info`` (their sum is the reward).
REWARD_TERMS: list[str]
ENV_SIZE_BYTES: int
MAX_ENVS: int
MAX_POLICIES: int
CONFIG_KEYS: list[str]
#: Per config key: ``(key, default in the randomized preset, default comes from the
#: preset, description)``, in the kernel's order.
CONFIG_TABLE: list[tuple[str, str, bool, str]]
#: Per config key, its value's type: ``float``, ``int``, ``bool``, ``str``, ``vec3`` (a
#: float or 3 floats), ``pair`` (low, high), ``kinds`` or ``profiles`` (lists of names).
CONFIG_KINDS: dict[str, str]
ISOLATED_CATEGORIES: list[str]
#: Per role: ``doc``, ``obs_dim``, ``supervising`` (the agent decides when accommodation
#: engages: scored by the benchmark), ``obs_fields`` (``(name, start, stop, unit,
#: description)`` per field of the default observation), ``observations`` (the same
#: rows per observation kind: ``"diagnostic"``, ``"measurements"``) and
#: ``action_space`` (``kind``: Gymnasium's class name, its arguments ``n`` or
#: ``low``/``high``/``shape``, ``width``, ``allowed``).
ROLES: dict[str, dict[str, Any]]

_Vec = npt.ArrayLike

def fault_magnitude(kind: str, base: float, scale: float, negative: bool) -> float:
    """The samplers' magnitude rule: ``base * scale`` (1 for a fixed kind), negated when
    ``negative`` and the kind is signed, clamped to the kind's valid range."""

def bench_physics(kind: str, steps: int) -> float:
    """Kernel physics steps per second on one thread (``plant``, ``detecting``, ``accommodating``, ``env``)."""

def bench_stages(kind: str, steps: int, lanes: bool = False) -> tuple[list[tuple[str, str, float]], float, float]:
    """Where a physics step's time goes (``detecting`` or ``accommodating``; with ``lanes``
    four sims at a time as the vector env steps them), on one thread: ``(stages,
    unprofiled_ns, profiled_ns)``, stages as ``(stage, what it holds, ns per physics
    step)`` in the order they run."""

@final
class ScaraArm:
    """Rigid-body dynamics of the RRP SCARA arm; a keyword left out (or None) is the
    paper's value: l1 = 1.0, l2 = 0.8, l3 = 0.6 m, m1 = 1.0, m2 = 0.8, m3 = 0.5 kg,
    g = 9.8 m/s^2. Lengths in [1e-3, 100] m, masses in [1e-3, 1e6] kg, g in [0, 100];
    bools are refused. States are accepted up to 1e6 per entry, torques up to 1e12."""

    def __new__(
        cls,
        *,
        l1: float | None = None,
        l2: float | None = None,
        l3: float | None = None,
        m1: float | None = None,
        m2: float | None = None,
        m3: float | None = None,
        g: float | None = None,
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
    def observation(self) -> str: ...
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
    def step(self, action: Any) -> tuple[npt.NDArray[np.float64], float, bool]:
        """One step with an action of the env's role: ``(obs, reward, terminated)``."""
    def info(self) -> dict[str, Any]:
        """The last step's ground truth and diagnostics, with the reward terms."""
    def reward_info(self) -> dict[str, Any]:
        """The last step's reward terms (the env's default ``info``)."""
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
    def _state(self) -> bytes: ...
    def write_info(self, out: npt.NDArray[np.float64]) -> None: ...
    @staticmethod
    def _from_state(state: bytes, num_threads: int) -> CoreBatch: ...
    @property
    def obs_dim(self) -> int: ...
    @property
    def observation(self) -> str: ...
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
        seeds: npt.NDArray[np.uint64] | None = None,
        mask: npt.NDArray[np.bool_] | None = None,
        faults: list[dict[str, Any]] | None = None,
        healthy: bool | None = None,
        faults_per_env: list[list[dict[str, Any]] | None] | None = None,
    ) -> None: ...
    def step(self, actions: npt.ArrayLike) -> None:
        """Step every sub-env; the results go to the output buffers."""
    def outputs(self) -> dict[str, npt.NDArray[Any]]:
        """Read-only views of the output buffers, by name (bound once, written in place)."""
    def refresh_truth(self) -> None: ...
    def set_truth_every_step(self, on: bool) -> None: ...
    def configure(self, configs: list[dict[str, Any] | None]) -> None: ...
    def rollout(
        self,
        policies: list[tuple[str, tuple[float, ...] | None]],
        max_steps: int,
        post_after: npt.NDArray[np.float64],
        trace: bool = False,
    ) -> dict[str, npt.NDArray[Any]]:
        """Run every sub-env to its episode's end once per native baseline policy
        (``never``, ``analytic_adaptive``, ``analytic_fixed`` with its threshold,
        ``analytic_calibrated`` with its 9 constants),
        sharing each episode while they agree; per-policy, per-episode sums and truth."""
    def _debug_panic_next_step(self, i: int) -> None: ...
