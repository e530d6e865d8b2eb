"""The classical sequential test tried against the calibrated threshold rule, on the
**validation** splits only (docs/theory.md, section 8): a one-sided CUSUM
``g_t = max(0, g_{t-1} + r_t - k)`` on ``r_t``, the largest peak ratio over the nine
channels divided by its calibrated constant (1 = the calibrated threshold), alarming
when ``g_t > h``; for each drift ``k`` the level ``h`` is 1.1 times the largest ``g``
over healthy episodes and pre-onset steps (as the threshold rule's level). Prints
each rule's validation score (score v3) and false alarms.

    python scripts/cusum_trial.py standard hard
"""

from __future__ import annotations

import sys

import numpy as np

from scara_fault.benchmark import evaluate
from scara_fault.calibration import calibrate, peak_traces
from scara_fault.rollout import episode_outcome, episode_score
from scara_fault.suites import get_suite

DRIFTS = (0.3, 0.5, 0.7, 0.85)


def _first(tt: np.ndarray, hit: np.ndarray) -> float:
    idx = np.flatnonzero(hit)
    return float(tt[idx[0]]) if idx.size else float("inf")


def _score(suite, traces, engage, activation) -> tuple[float, int]:
    sh, sf, fa = [], [], 0
    for (tt, pp), act in zip(traces, activation, strict=True):
        eng = engage(tt, pp)
        healthy = not np.isfinite(act)
        o = episode_outcome(healthy, eng, act)
        (sh if healthy else sf).append(episode_score(healthy, o, eng - act if o == "detected" else float("nan")))
        fa += o == "false_alarm"
    return 0.5 * (float(np.mean(sh)) + float(np.mean(sf))), fa


def _cusum(r: np.ndarray, k: float) -> np.ndarray:
    g, acc = np.zeros_like(r), 0.0
    for i, x in enumerate(r):
        acc = max(0.0, acc + x - k)
        g[i] = acc
    return g


def main() -> None:
    for name in sys.argv[1:] or ["standard", "hard"]:
        val = get_suite(name, split="validation")
        traces = peak_traces(val)
        act = [m.activation if np.isfinite(m.activation) else float("inf") for m in evaluate("noftc", val)]
        c = calibrate(val, traces=traces).array
        sc, fa = _score(val, traces, lambda tt, pp, c=c: _first(tt, np.any(pp > c, axis=(1, 2))), act)
        print(f"{val.id}: calibrated threshold rule {sc:.2f} ({fa} false alarms)")
        for k in DRIFTS:
            quiet = []
            for ep, (tt, pp) in zip(val.episodes, traces, strict=True):
                g = _cusum(np.max(pp / c, axis=(1, 2)), k)
                keep = tt <= min((f["onset"] for f in ep.faults), default=np.inf)
                if keep.any():
                    quiet.append(g[keep].max())
            h = 1.1 * max(quiet)
            sc, fa = _score(
                val, traces, lambda tt, pp, k=k, h=h, c=c: _first(tt, _cusum(np.max(pp / c, axis=(1, 2)), k) > h), act
            )
            print(f"  CUSUM k = {k}, h = {h:.3f}: {sc:.2f} ({fa} false alarms)")


if __name__ == "__main__":
    main()
