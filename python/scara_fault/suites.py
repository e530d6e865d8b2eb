"""Versioned, seeded scenario suites for benchmarking supervisors.

A suite is one environment configuration and a fixed list of episodes, each a seed
and the faults to force (``None``: healthy). The list is generated from the suite's
own seed, so ``get_suite("standard")`` is the same on every machine; bump the
version when a definition changes.

Evaluation seeds are ``EVAL_SEED_BASE + index`` (>= 10**9); training seeds must be
below ``EVAL_SEED_BASE`` (``scara-fault train`` enforces it), so evaluation episodes
never appear in training.

Every suite also has a **validation split** (``get_suite(name, split="validation")``):
the same episode structure (counts, kinds, joints, profiles, bands) with its own draws
of magnitudes and onsets and seeds from ``VALIDATION_SEED_BASE`` (2 * 10**9), disjoint
from training and test seeds. Select checkpoints or hyperparameters on it, report on
the test split.

| suite | version | env | episodes |
|---|---|---|---|
| ``paper`` | 3 | ``preset="paper"`` | 1008 healthy + the paper's viscous, Coulomb and actuator-gain faults x 3 joints x 2 magnitudes: 1026 |
| ``standard`` | 3 | ``preset="randomized"`` (modelling uncertainty) | 1008 healthy + every fault kind x joint x profile x band: 384 faulty (below / near / above the guaranteed size for the 8 kinds that have one, low / high for the other 4) |
| ``hard`` | 3 | randomized with 10 % mass and 5 % length mismatch, 3x noise, 0.5 N m disturbance | 1008 healthy + the standard-v3 faulty set + 36 episodes with 2-3 simultaneous faults: 420 faulty |
| ``mismatch`` | 1 | randomized with the true plant's box 2x the assumed one (``plant_excess=2``) and 0.5 mrad / 0.5 mm position encoders (``quantization=5e-4``): outside the thresholds' premise | 1008 healthy + the standard-v3 faulty set |
| ``*-v2`` | 2 | as v3 | 24 / 144 / 96 healthy; bands low / high of the kinds' sampling ranges (``hard``: 60 small faults, 30 incipient, 36 several, 24 sensor) |
| ``*-v1`` | 1 | as v2 | 6 / 48 / 48 healthy (24 / 336 / 198 in all) |

**v3** resolves what the benchmark claims: at least 1000 healthy episodes per suite
(no false alarm in 1008 bounds the rate below 0.3 % at 95 %, the rule of three), and
magnitude bands relative to each kind's *guaranteed-detectable size* ``G`` (the fault
the guaranteed thresholds must detect at the median healthy state of the ``standard``
env, ``_GUARANTEED``, from ``scripts/guaranteed_sizes.py``): ``below`` 0.3-0.6 G,
``near`` 0.8-1.25 G, ``above`` 1.5-3 G (clamped to the kind's valid range: an actuator
gain loss is at most 0.95, below the 2.3 and 4.9 of ``G`` on q1, q2, so those
``near``/``above`` faults are as large as allowed). On ``hard`` the bound promises
nothing for torque faults on q1, q2 (its coupling bound ``Ē_jj`` exceeds 1), so its
bands use the ``standard`` sizes. ``mismatch`` measures robustness where the
thresholds promise nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scara_fault._core import FAULT_KIND_TABLE, fault_magnitude

__all__ = [
    "EVAL_SEED_BASE",
    "LATEST",
    "SPLITS",
    "VALIDATION_SEED_BASE",
    "SUITES",
    "SUITE_IDS",
    "V3_HEALTHY",
    "VERSIONS",
    "MISMATCH_ENV",
    "Episode",
    "Suite",
    "get_suite",
]

#: First evaluation seed; training seeds must be smaller.
EVAL_SEED_BASE = 10**9
#: First seed of the validation split (above every test seed).
VALIDATION_SEED_BASE = 2 * 10**9
#: The splits of a suite: ``test`` (what results report) and ``validation`` (for selection).
SPLITS = ("test", "validation")


@dataclass(frozen=True)
class Episode:
    """One benchmark episode: the reset seed and the forced faults (``[]`` = healthy)."""

    seed: int
    faults: tuple[dict[str, Any], ...]
    #: The magnitude band (v3: ``below``/``near``/``above`` the guaranteed size, or
    #: ``low``/``high``; "" for older versions and healthy episodes).
    band: str = ""

    @property
    def healthy(self) -> bool:
        return not self.faults

    @property
    def label(self) -> str:
        """``healthy`` or the first fault's kind (with ``+`` for several)."""
        if not self.faults:
            return "healthy"
        return self.faults[0]["kind"] + ("+" if len(self.faults) > 1 else "")


@dataclass(frozen=True)
class Suite:
    """A named, versioned list of episodes and the env configuration they run in."""

    name: str
    version: int
    env_kwargs: dict[str, Any] = field(hash=False)
    episodes: tuple[Episode, ...] = field(hash=False)
    max_episode_steps: int = 500
    split: str = "test"

    @property
    def id(self) -> str:
        """``standard-v2``; the validation split is ``standard-v2-validation``."""
        return f"{self.name}-v{self.version}" + ("" if self.split == "test" else f"-{self.split}")


def _magnitude(kind: str, band: str, rng: np.random.Generator, scale: float = 1.0) -> float:
    lo, hi = FAULT_KIND_TABLE[kind]["sample"]
    negative = bool(FAULT_KIND_TABLE[kind]["signed"] and rng.random() < 0.5)
    return fault_magnitude(kind, lo if band == "low" else hi, scale, negative)


def _fault(kind: str, joint: int, magnitude: float, onset: float, profile: str, rng: np.random.Generator) -> dict:
    f: dict[str, Any] = {"kind": kind, "joint": joint, "magnitude": magnitude, "onset": onset, "profile": profile}
    if profile == "incipient":
        f["kappa"] = float(rng.uniform(1.0, 4.0))
    elif profile == "intermittent":
        f["period"], f["duty"] = float(rng.uniform(0.3, 0.8)), float(rng.uniform(0.4, 0.7))
    elif profile == "region":
        f["region_var"], f["region"] = "speed", (float(rng.uniform(0.05, 0.2)), 100.0)
    return f


#: The fault kinds of the suites, pinned (a kind added to the kernel does not change a
#: versioned suite; a new suite version may add it).
_KINDS = (
    "viscous",
    "coulomb",
    "stribeck",
    "misbalance",
    "actuator_gain",
    "actuator_bias",
    "actuator_lock",
    "actuator_saturation",
    "sensor_bias",
    "sensor_drift",
    "sensor_stuck",
    "sensor_noise",
)
_PROFILES = ("abrupt", "incipient", "intermittent", "region")
_SENSOR = [k for k in _KINDS if k.startswith("sensor_")]
#: Healthy episodes per suite and version: v2 has enough for a false-alarm rate of
#: 0.01 to be resolved (one alarm in 144 healthy ``standard`` episodes is 0.007).
_HEALTHY = {"paper": {1: 6, 2: 24}, "standard": {1: 48, 2: 144}, "hard": {1: 48, 2: 96}}
#: The newest version of every suite (what a bare name means).
LATEST = 3
#: The versions each suite has (``mismatch`` starts at v1 with the v3 structure).
VERSIONS = {"paper": (1, 2, 3), "standard": (1, 2, 3), "hard": (1, 2, 3), "mismatch": (1,)}
#: Healthy episodes in every v3 suite (and mismatch-v1).
V3_HEALTHY = 1008
#: The guaranteed-detectable size per kind and joint (q1, q2, q3) at the median state of
#: healthy ``standard`` episodes: ``python scripts/guaranteed_sizes.py standard`` (pinned:
#: the v3 suites' bands are defined by these numbers, not by today's kernel).
_GUARANTEED = {
    "actuator_bias": (4.41, 3.11, 3.13),
    "actuator_gain": (2.31, 4.94, 0.606),
    "coulomb": (4.41, 3.11, 3.13),
    "misbalance": (4.41, 3.11, 3.13),
    "sensor_bias": (0.00148, 0.00151, 0.0015),
    "sensor_drift": (0.00742, 0.00755, 0.00749),
    "stribeck": (4.41, 3.11, 3.13),
    "viscous": (11.6, 10.9, 42.7),
}
#: The v3 bands, as factors on the guaranteed size.
_REL_BANDS = {"below": (0.3, 0.6), "near": (0.8, 1.25), "above": (1.5, 3.0)}


def _paper(version: int, split: str) -> Suite:
    rng = np.random.default_rng(1 + _RNG_SHIFT[split])
    eps: list[tuple[dict, ...]] = [()] * _HEALTHY["paper"][version]
    for kind in ("viscous", "coulomb", "actuator_gain"):
        for joint in range(3):
            for band in ("low", "high"):
                onset = float(rng.uniform(1.0, 3.0))
                eps.append((_fault(kind, joint, _magnitude(kind, band, rng), onset, "abrupt", rng),))
    return Suite("paper", version, {"preset": "paper"}, _number(eps, "paper", 0, version, split), split=split)


def _standard(version: int, split: str) -> Suite:
    rng = np.random.default_rng(2 + _RNG_SHIFT[split])
    eps: list[tuple[dict, ...]] = [()] * _HEALTHY["standard"][version]
    for kind in _KINDS:
        for joint in range(3):
            for profile in _PROFILES:
                for band in ("low", "high"):
                    onset = float(rng.uniform(1.0, 3.0))
                    eps.append((_fault(kind, joint, _magnitude(kind, band, rng), onset, profile, rng),))
    return Suite(
        "standard", version, {"preset": "randomized"}, _number(eps, "standard", 100_000, version, split), split=split
    )


HARD_ENV: dict[str, Any] = {
    "preset": "randomized",
    "mass_mismatch": 0.10,
    "length_mismatch": 0.05,
    "noise_q": 3e-4,
    "noise_qd": 3e-3,
    "disturbance": 0.5,
}
"""The env of the ``hard`` suite (and of ``ScaraFaultHard-v0``)."""


def _hard(version: int, split: str) -> Suite:
    rng = np.random.default_rng(3 + _RNG_SHIFT[split])
    eps: list[tuple[dict, ...]] = [()] * _HEALTHY["hard"][version]
    kinds = [k for k in _KINDS if k not in ("actuator_lock", "sensor_stuck")]
    for kind in kinds:  # small faults
        for joint in range(3):
            for _ in range(2):
                onset = float(rng.uniform(1.0, 3.0))
                m = _magnitude(kind, "low", rng, float(rng.uniform(0.3, 0.5)))
                eps.append((_fault(kind, joint, m, onset, "abrupt", rng),))
    for kind in kinds:  # incipient faults
        for joint in range(3):
            onset = float(rng.uniform(0.5, 2.0))
            eps.append((_fault(kind, joint, _magnitude(kind, "low", rng), onset, "incipient", rng),))
    for _ in range(36):  # several faults at once
        n = int(rng.integers(2, 4))
        joints = rng.permutation(3)[:n]
        fs = []
        for joint in joints:
            kind = str(rng.choice(_KINDS))
            profile = str(rng.choice(_PROFILES))
            fs.append(
                _fault(kind, int(joint), _magnitude(kind, "low", rng), float(rng.uniform(1.0, 3.5)), profile, rng)
            )
        eps.append(tuple(fs))
    for kind in _SENSOR:  # sensor faults
        for joint in range(3):
            for band in ("low", "high"):
                profile = str(rng.choice(_PROFILES))
                eps.append(
                    (_fault(kind, joint, _magnitude(kind, band, rng), float(rng.uniform(1.0, 3.0)), profile, rng),)
                )
    return Suite("hard", version, dict(HARD_ENV), _number(eps, "hard", 200_000, version, split), split=split)


#: The validation split draws its fault parameters from another stream.
_RNG_SHIFT = {"test": 0, "validation": 1000}
_SEED_BASE = {"test": EVAL_SEED_BASE, "validation": VALIDATION_SEED_BASE}


def _number(
    faults: list[tuple[dict, ...]], name: str, offset: int, version: int, split: str = "test"
) -> tuple[Episode, ...]:
    # Healthy episodes a version adds over v1 take fresh seeds after v1's range, so
    # every version shares every faulty episode's seed.
    extra = _HEALTHY[name][version] - _HEALTHY[name][1]
    out = []
    for i, f in enumerate(faults):
        if i < extra:
            seed = _SEED_BASE[split] + offset + 50_000 + i
        else:
            seed = _SEED_BASE[split] + offset + i - extra
        out.append(Episode(seed, f))
    return tuple(out)


def _relative(kind: str, joint: int, band: str, rng: np.random.Generator) -> float:
    """A v3 magnitude: ``band`` (``below``/``near``/``above``) of the guaranteed size,
    or the v2 ``low``/``high`` band for a kind without one."""
    if kind not in _GUARANTEED:
        return _magnitude(kind, band, rng)
    lo, hi = _REL_BANDS[band]
    base = _GUARANTEED[kind][joint] * float(rng.uniform(lo, hi))
    negative = bool(FAULT_KIND_TABLE[kind]["signed"] and rng.random() < 0.5)
    vlo, vhi = FAULT_KIND_TABLE[kind]["valid"]
    # The kernel clamps to the valid range; stay inside it (an actuator gain of 0.95
    # would leave 5 % of the torque: 0.9 is the largest v3 draws).
    top = min(vhi, 0.9) if kind == "actuator_gain" else vhi
    return float(np.clip(fault_magnitude(kind, base, 1.0, negative), vlo, top))


def _v3_faulty(rng: np.random.Generator) -> list[tuple[tuple[dict, ...], str]]:
    """Every kind x joint x profile x band, the bands relative to the guaranteed size."""
    eps: list[tuple[tuple[dict, ...], str]] = []
    for kind in _KINDS:
        bands = tuple(_REL_BANDS) if kind in _GUARANTEED else ("low", "high")
        for joint in range(3):
            for profile in _PROFILES:
                for band in bands:
                    onset = float(rng.uniform(1.0, 3.0))
                    f = _fault(kind, joint, _relative(kind, joint, band, rng), onset, profile, rng)
                    eps.append(((f,), band))
    return eps


def _several(rng: np.random.Generator, count: int) -> list[tuple[tuple[dict, ...], str]]:
    eps = []
    for _ in range(count):
        n = int(rng.integers(2, 4))
        joints = rng.permutation(3)[:n]
        fs = []
        for joint in joints:
            kind = str(rng.choice(_KINDS))
            profile = str(rng.choice(_PROFILES))
            band = "near" if kind in _GUARANTEED else "low"
            onset = float(rng.uniform(1.0, 3.5))
            fs.append(_fault(kind, int(joint), _relative(kind, int(joint), band, rng), onset, profile, rng))
        eps.append((tuple(fs), "several"))
    return eps


#: Where each v3 suite's seeds start (above v1/v2's ranges).
_V3_OFFSET = {"paper": 300_000, "standard": 400_000, "hard": 500_000, "mismatch": 600_000}

MISMATCH_ENV: dict[str, Any] = {"preset": "randomized", "plant_excess": 2.0, "quantization": 5e-4}
"""The env of the ``mismatch`` suite: the true plant's box twice the assumed one,
quantised position readings."""


def _v3(name: str, version: int, split: str) -> Suite:
    rng = np.random.default_rng(10 + list(_V3_OFFSET).index(name) + _RNG_SHIFT[split])
    eps: list[tuple[tuple[dict, ...], str]] = [((), "")] * V3_HEALTHY
    if name == "paper":
        for kind in ("viscous", "coulomb", "actuator_gain"):
            for joint in range(3):
                for band in ("low", "high"):
                    onset = float(rng.uniform(1.0, 3.0))
                    eps.append(((_fault(kind, joint, _magnitude(kind, band, rng), onset, "abrupt", rng),), band))
        env: dict[str, Any] = {"preset": "paper"}
    else:
        eps += _v3_faulty(rng)
        if name == "hard":
            eps += _several(rng, 36)
        env = {"standard": {"preset": "randomized"}, "hard": HARD_ENV, "mismatch": MISMATCH_ENV}[name]
    base = _SEED_BASE[split] + _V3_OFFSET[name]
    episodes = tuple(Episode(base + i, f, band) for i, (f, band) in enumerate(eps))
    return Suite(name, version, dict(env), episodes, split=split)


_BUILDERS = {"paper": _paper, "standard": _standard, "hard": _hard, "mismatch": None}
#: The suite names.
SUITES: tuple[str, ...] = tuple(_BUILDERS)
#: Every loadable suite id.
SUITE_IDS: tuple[str, ...] = tuple(f"{n}-v{v}" for n in SUITES for v in VERSIONS[n])


def get_suite(name: str, split: str = "test") -> Suite:
    """The suite called ``name``: ``paper``, ``standard``, ``hard`` (the newest
    version, v3) or ``mismatch`` (v1), or an explicit ``paper-v1``, ``standard-v2``, ...
    (older versions kept loadable for comparison; they run on today's kernel).
    ``split="validation"`` gives its validation split (see the module docstring)."""
    if split not in SPLITS:
        raise ValueError(f"split = {split!r}: expected one of {list(SPLITS)}")
    base, _, ver = name.partition("-v")
    if base not in _BUILDERS or (ver and ver not in {str(v) for v in VERSIONS[base]}):
        raise ValueError(f"unknown suite {name!r}: expected one of {list(SUITES) + list(SUITE_IDS)}")
    version = int(ver) if ver else VERSIONS[base][-1]
    builder = _BUILDERS[base]
    if builder is None or version >= 3:
        return _v3(base, version, split)
    return builder(version, split)
