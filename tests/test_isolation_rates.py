"""The isolation bank's category rates where they were chosen: the validation splits.

``COMPARE_RATIO`` (src/isolation.rs) was chosen as the largest ratio whose share of
wrong categories among detected non-sensor faults stays at most 0.05 on the
validation splits of ``standard-v3`` and ``hard-v3``. The kernel is deterministic, so
these rates are fixed numbers; the bounds below leave room only for what a deliberate
change should move. Dropping one condition of the comparison (the nominal-torque fit
beside the held-torque one), reverting to the worst-case category exclusion or making
a rough velocity residual always win fails here."""

from __future__ import annotations

import numpy as np
import pytest

from scara_fault.benchmark import evaluate
from scara_fault.suites import get_suite


def _rates(suite: str) -> tuple[float, float, float, int]:
    s = get_suite(suite, split="validation")
    ms = [m for m in evaluate("analytic-adaptive", s, num_envs=64) if m.bank_class]
    non = np.array([m.bank_class for m in ms if m.fault_class != "sensor"])
    sensor = np.array([m.bank_class for m in ms if m.fault_class == "sensor"])
    return (
        float(np.mean(non == "correct")),
        float(np.mean(non == "wrong")),
        float(np.mean(sensor == "correct")),
        len(non),
    )


@pytest.mark.parametrize(
    ("suite", "correct", "wrong", "sensor"),
    [("standard-v3", 0.45, 0.05, 0.99), ("hard-v3", 0.28, 0.05, 0.95)],
)
def test_category_rates_on_the_validation_split(suite: str, correct: float, wrong: float, sensor: float) -> None:
    c, w, s, n = _rates(suite)
    assert n > 100, f"{suite}: only {n} detected non-sensor faults"
    assert c >= correct, f"{suite}: non-sensor category correct {c:.3f} < {correct}"
    assert w <= wrong, f"{suite}: non-sensor category wrong {w:.3f} > {wrong}"
    assert s >= sensor, f"{suite}: sensor category correct {s:.3f} < {sensor}"
