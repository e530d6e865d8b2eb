"""``scara-fault report DIR``: tables and plots from a study's Parquet results."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from scara_fault.study import read_results

__all__ = ["make_report"]

_UNCERTAINTY = (
    "mass_mismatch",
    "length_mismatch",
    "payload_max",
    "friction_viscous",
    "friction_coulomb",
    "disturbance",
    "noise_q",
    "noise_qd",
)


def _bins(x: np.ndarray, n: int = 6) -> np.ndarray:
    x = x[np.isfinite(x)]
    if x.size == 0 or x.min() == x.max():
        return np.array([x.min() if x.size else 0.0, (x.max() if x.size else 0.0) + 1e-12])
    lo, hi = float(x.min()), float(x.max())
    if lo > 0 and hi / lo > 10 and np.median(x) < lo + 0.25 * (hi - lo):  # log-spread (loguniform): geometric bins
        return np.geomspace(x.min(), x.max(), n + 1)
    return np.linspace(x.min(), x.max(), n + 1)


def _rate_by_bin(x: np.ndarray, hit: np.ndarray, edges: np.ndarray) -> list[tuple[float, float, int]]:
    out = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = (x >= lo) & ((x < hi) | (hi == edges[-1]) & (x <= hi))
        geometric = edges[0] > 0 and np.allclose(edges[1:] / edges[:-1], edges[1] / edges[0])
        centre = float(np.sqrt(lo * hi)) if geometric and len(edges) > 2 else 0.5 * (lo + hi)
        out.append((centre, float(hit[m].mean()) if m.any() else float("nan"), int(m.sum())))
    return out


def make_report(out: str | Path) -> Path:
    """Write ``report.md`` and PNG plots into ``out``; returns the report path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    t = read_results(out).to_pydict()
    cols = {k: np.asarray(v) for k, v in t.items()}
    policies = sorted(set(cols["policy"]))
    lines = [f"# Study report: {out}", "", f"{len(set(cols['episode']))} episodes, policies: {', '.join(policies)}", ""]

    # 0. Rates over their own populations, and the kernel bank's isolation.
    lines += [
        "## Overall",
        "",
        "| policy | healthy episodes | false-alarm rate (healthy) | faulty episodes | detection (faulty) "
        "| premature (faulty) | bank joint correct / wrong / undecided | bank class correct / wrong / undecided |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for pol in policies:
        m = cols["policy"] == pol
        h, f = m & cols["healthy"], m & ~cols["healthy"]
        fa = float(np.mean(cols["outcome"][h] == "false_alarm")) if h.any() else float("nan")
        det = float(np.mean(cols["outcome"][f] == "detected")) if f.any() else float("nan")
        pre = float(np.mean(cols["outcome"][f] == "premature")) if f.any() else float("nan")
        iso = []
        for key in ("bank_joint", "bank_class"):
            v = cols[key][f] if key in cols else np.array([])
            v = v[v != ""]
            shares = " / ".join(f"{np.mean(v == w):.2f}" for w in ("correct", "wrong", "undecided"))
            iso.append(shares if v.size else "-")
        lines.append(
            f"| {pol} | {int(h.sum())} | {fa:.4f} | {int(f.sum())} | {det:.3f} | {pre:.4f} | {iso[0]} | {iso[1]} |"
        )
    lines.append("")

    # 1. Detection probability and delay vs magnitude, per kind and policy.
    faulty = ~cols["healthy"]
    kinds = sorted(set(cols["fault_kind"][faulty]))
    fig, axes = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
    lines += [
        "## Detection vs fault magnitude",
        "",
        "| policy | kind | magnitude scale | episodes | detection probability | mean delay (s) |",
        "|---|---|---|---|---|---|",
    ]
    edges = _bins(cols["magnitude_scale"][faulty])
    for pol in policies:
        for kind in kinds:
            m = faulty & (cols["policy"] == pol) & (cols["fault_kind"] == kind)
            x = cols["magnitude_scale"][m]
            det = cols["outcome"][m] == "detected"
            rates = _rate_by_bin(x, det, edges)
            delays = _rate_by_bin(x[det], cols["delay"][m][det], edges) if det.any() else []
            for (c, r, k), d in zip(rates, delays or [(0, float("nan"), 0)] * len(rates), strict=True):
                lines.append(f"| {pol} | {kind} | {c:.2f} | {k} | {r:.3f} | {d[1]:.3f} |")
            axes[0].plot([r[0] for r in rates], [r[1] for r in rates], "o-", label=f"{pol} / {kind}")
            if delays:
                axes[1].plot([d[0] for d in delays], [d[1] for d in delays], "o-", label=f"{pol} / {kind}")
    axes[0].set_ylabel("detection probability")
    axes[1].set_ylabel("mean detection delay (s)")
    axes[1].set_xlabel("fault magnitude (x the kind's mid-range)")
    axes[0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "detection_vs_magnitude.png", dpi=110)
    plt.close(fig)

    # 2. False-alarm rate vs the most varied uncertainty parameter.
    spread = {k: float(np.ptp(cols[k])) / (abs(float(np.mean(cols[k]))) + 1e-12) for k in _UNCERTAINTY if k in cols}
    unc = max(spread, key=lambda k: spread[k]) if spread else "mass_mismatch"
    fa = cols["outcome"] == "false_alarm"  # healthy episodes only (faulty ones end "premature")
    edges = _bins(cols[unc])
    lines += [
        "",
        f"## False-alarm rate (over healthy episodes) vs {unc}",
        "",
        f"| policy | {unc} | healthy episodes | false-alarm rate |",
        "|---|---|---|---|",
    ]
    fig, ax = plt.subplots(figsize=(6, 4))
    for pol in policies:
        m = (cols["policy"] == pol) & cols["healthy"]
        rates = _rate_by_bin(cols[unc][m], fa[m], edges)
        lines += [f"| {pol} | {c:.4g} | {k} | {r:.3f} |" for c, r, k in rates]
        ax.plot([r[0] for r in rates], [r[1] for r in rates], "o-", label=pol)
    ax.set_xlabel(unc)
    ax.set_ylabel("false-alarm rate (healthy episodes)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "false_alarms_vs_uncertainty.png", dpi=110)
    plt.close(fig)

    # 3. RMSE improvement of accommodation, paired with noftc on the same episodes.
    lines += ["", "## RMSE improvement of accommodation (faulty joint, paired with noftc)", ""]
    if "noftc" in policies and len(policies) > 1:
        base = {
            (e,): r for e, r, p in zip(cols["episode"], _faulty_rmse(cols), cols["policy"], strict=True) if p == "noftc"
        }
        lines += ["| policy | kind | episodes | median RMSE(noftc) / RMSE(policy) |", "|---|---|---|---|"]
        fig, ax = plt.subplots(figsize=(6, 4))
        for pol in policies:
            if pol == "noftc":
                continue
            ratios: dict[str, list[float]] = {}
            for e, r, p, k, h in zip(
                cols["episode"], _faulty_rmse(cols), cols["policy"], cols["fault_kind"], cols["healthy"], strict=True
            ):
                if p == pol and not h and (e,) in base and r > 0:
                    ratios.setdefault(k, []).append(base[(e,)] / r)
            for kind, v in sorted(ratios.items()):
                lines.append(f"| {pol} | {kind} | {len(v)} | {np.median(v):.2f} |")
            allr = np.concatenate([np.asarray(v) for v in ratios.values()]) if ratios else np.array([])
            if allr.size:
                ax.hist(np.log10(allr), bins=40, histtype="step", label=pol)
        ax.set_xlabel("log10 RMSE(noftc) / RMSE(policy)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "rmse_improvement.png", dpi=110)
        plt.close(fig)
    else:
        lines.append("(needs `noftc` and another policy in the study)")
    lines += [
        "",
        "![](detection_vs_magnitude.png)",
        "![](false_alarms_vs_uncertainty.png)",
        "![](rmse_improvement.png)",
        "",
    ]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def _faulty_rmse(cols: dict[str, Any]) -> np.ndarray:
    j = np.clip(cols["fault_joint"], 0, 2)
    stacked = np.stack([cols["rmse_q1"], cols["rmse_q2"], cols["rmse_q3"]], axis=1)
    return stacked[np.arange(j.size), j]
