"""Named, fixed fault scenarios for reproducible benchmarks (``reset(options=...)``)."""

from __future__ import annotations

from typing import Any

#: The paper's section-4 faults (Coulomb/stiction and viscous component faults, an
#: actuator fault) one at a time, and all three at once on different joints. Pass one
#: as ``env.reset(options={"faults": PAPER_SCENARIOS["viscous"]})``.
PAPER_SCENARIOS: dict[str, list[dict[str, Any]]] = {
    "viscous": [{"kind": "viscous", "joint": 0, "magnitude": 4.0, "onset": 1.0}],
    "coulomb": [{"kind": "coulomb", "joint": 1, "magnitude": 2.0, "onset": 1.0}],
    "actuator": [{"kind": "actuator_gain", "joint": 2, "magnitude": 0.5, "onset": 1.0}],
    "combined": [
        {"kind": "actuator_gain", "joint": 0, "magnitude": 0.4, "onset": 1.0},
        {"kind": "viscous", "joint": 1, "magnitude": 3.0, "onset": 1.5},
        {"kind": "coulomb", "joint": 2, "magnitude": 2.0, "onset": 2.0},
    ],
}
