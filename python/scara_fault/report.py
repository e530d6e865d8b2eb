"""``scara-fault report DIR``: tables and plots from a study's Parquet results."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from scara_fault._core import CONFIG_KINDS, CONFIG_TABLE
from scara_fault.study import ENV_OWNED, read_results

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


#: Units of the uncertainty columns, for axis labels and table headers.
_UNITS = {
    "mass_mismatch": "relative",
    "length_mismatch": "relative",
    "payload_max": "kg",
    "friction_viscous": "N m s/rad",
    "friction_coulomb": "N m",
    "disturbance": "N m",
    "noise_q": "rad",
    "noise_qd": "rad/s",
}


def _kernel_unit(key: str) -> str:
    """A kernel option's unit, from its description in the kernel's config table (the
    last short parenthesis, as in "physics step (s)"); "-" for a pure number."""
    doc = next(d for k, _, _, d in CONFIG_TABLE if k == key)
    units = [u for u in re.findall(r"\(([^()]{1,24})\)", doc) if not re.search(r"\b(below|above|the|or|role)\b|=", u)]
    return units[-1] if units else "-"


def _bins(x: np.ndarray, n: int = 6) -> np.ndarray:
    """Bin edges for ``x``: one bin per value when it takes at most ``n`` values (a
    ``choice``), geometric for log-spread data, else ``n`` equal bins."""
    x = x[np.isfinite(x)]
    if x.size == 0 or x.min() == x.max():
        return np.array([x.min() if x.size else 0.0, (x.max() if x.size else 0.0) + 1e-12])
    u = np.unique(x)
    if u.size <= n:  # discrete: edges half-way between the values
        mid = 0.5 * (u[:-1] + u[1:])
        return np.concatenate([[u[0]], mid, [u[-1]]])
    lo, hi = float(x.min()), float(x.max())
    if lo > 0 and hi / lo > 10 and np.median(x) < lo + 0.25 * (hi - lo):  # log-spread (loguniform): geometric bins
        return np.geomspace(x.min(), x.max(), n + 1)
    return np.linspace(x.min(), x.max(), n + 1)


def _in_bin(x: np.ndarray, lo: float, hi: float, edges: np.ndarray) -> np.ndarray:
    return (x >= lo) & ((x < hi) | (hi == edges[-1]) & (x <= hi))


def _rate_by_bin(x: np.ndarray, hit: np.ndarray, edges: np.ndarray) -> list[tuple[float, float, int]]:
    out = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = _in_bin(x, lo, hi, edges)
        geometric = edges[0] > 0 and np.allclose(edges[1:] / edges[:-1], edges[1] / edges[0])
        centre = float(np.sqrt(lo * hi)) if geometric and len(edges) > 2 else 0.5 * (lo + hi)
        if m.any() and np.unique(x[m]).size == 1:  # a discrete value: its own position
            centre = float(x[m][0])
        out.append((centre, float(hit[m].mean()) if m.any() else float("nan"), int(m.sum())))
    return out


def _mean_by_bin(x: np.ndarray, v: np.ndarray, edges: np.ndarray) -> list[tuple[float, float, int, float, float]]:
    """Per bin: ``(centre, mean of v, count, ci_low, ci_high)``, the CI a 95 %
    percentile bootstrap of the mean (1000 resamples, seeded; NaN for an empty bin)."""
    rng = np.random.default_rng(0)
    out = []
    for (c, mean, k), (lo, hi) in zip(_rate_by_bin(x, v, edges), zip(edges[:-1], edges[1:], strict=True), strict=True):
        vals = v[_in_bin(x, lo, hi, edges)]
        if vals.size:
            boots = vals[rng.integers(0, vals.size, size=(1000, vals.size))].mean(axis=1)
            ci = np.percentile(boots, [2.5, 97.5])
            out.append((c, mean, k, float(ci[0]), float(ci[1])))
        else:
            out.append((c, mean, k, float("nan"), float("nan")))
    return out


def wilson(hits: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial rate (95 % by default); ``(nan, nan)`` for n = 0."""
    if n == 0:
        return float("nan"), float("nan")
    p = hits / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def _log_ticks(ax: Any, edges: np.ndarray) -> None:
    """A log axis labelled at the bin centres (log-spread data, geometric bins)."""
    ax.set_xscale("log")
    centres = np.sqrt(edges[:-1] * edges[1:])
    ax.set_xticks(centres, [f"{c:.2g}" for c in centres])
    ax.minorticks_off()


def _geometric(edges: np.ndarray) -> bool:
    return bool(edges[0] > 0 and len(edges) > 2 and np.allclose(edges[1:] / edges[:-1], edges[1] / edges[0]))


def _rate_plot(ax: Any, rates: list[tuple[float, float, int]], hits: list[int], label: str, offset: float) -> None:
    """Rates with Wilson 95 % intervals; bins with fewer than 10 episodes hollow."""
    xs = np.array([r[0] for r in rates]) * offset
    ys = np.array([r[1] for r in rates])
    ci = np.array([wilson(h, r[2]) for h, r in zip(hits, rates, strict=True)])
    err = np.abs(np.vstack([ys - ci[:, 0], ci[:, 1] - ys]))
    line = ax.errorbar(xs, ys, yerr=err, fmt="-", capsize=2, lw=1.2, label=label)
    color = line[0].get_color()
    small = np.array([r[2] < 10 for r in rates])
    ax.plot(xs[~small], ys[~small], "o", color=color, ms=4)
    ax.plot(xs[small], ys[small], "o", mfc="white", color=color, ms=4)


def _pyplot(plots: bool) -> Any:
    """matplotlib's pyplot (Agg), or None when ``plots`` is off or matplotlib is not
    installed (the ``plot`` extra; a warning says so and the tables are written)."""
    if not plots:
        return None
    try:
        import matplotlib
    except ImportError:
        import warnings

        warnings.warn(
            "matplotlib is not installed: writing report.md without its plots (pip install 'scara-fault[plot]')",
            stacklevel=3,
        )
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def make_report(out: str | Path, *, plots: bool = True) -> Path:
    """Write ``report.md`` and, with matplotlib, PNG plots into ``out``; returns the
    report path. Without matplotlib (or with ``plots=False``) the tables alone are
    written."""
    plt = _pyplot(plots)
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
    lines += [
        "## Detection vs fault magnitude",
        "",
        "| policy | kind | magnitude scale | episodes | detection probability [95 % Wilson] | mean delay (s) |",
        "|---|---|---|---|---|---|",
    ]
    # As many bins as keep about 10 episodes per kind, policy and bin (at most 6).
    per_kind = int(np.sum(faulty & (cols["policy"] == policies[0]))) / max(1, len(kinds))
    edges = _bins(cols["magnitude_scale"][faulty], n=int(np.clip(per_kind // 10, 2, 6)))
    drawn = [p for p in policies if np.any((cols["policy"] == p) & faulty & (cols["outcome"] == "detected"))]
    series: dict[str, list[tuple[str, float, Any, list[int], Any]]] = {p: [] for p in drawn}
    for pol in drawn or policies[:1]:
        for i, kind in enumerate(kinds):
            m = faulty & (cols["policy"] == pol) & (cols["fault_kind"] == kind)
            x = cols["magnitude_scale"][m]
            det = cols["outcome"][m] == "detected"
            rates = _rate_by_bin(x, det, edges)
            hits = [int(np.sum(det & _in_bin(x, lo, hi, edges))) for lo, hi in zip(edges[:-1], edges[1:], strict=True)]
            delays = _mean_by_bin(x[det], cols["delay"][m][det], edges) if det.any() else []
            for (c, r, k), h, d in zip(
                rates, hits, delays or [(0, float("nan"), 0, 0.0, 0.0)] * len(rates), strict=True
            ):
                lo, hi = wilson(h, k)
                lines.append(f"| {pol} | {kind} | {c:.2f} | {k} | {r:.3f} [{lo:.2f}, {hi:.2f}] | {d[1]:.3f} |")
            if pol in series:
                offset = 1.0 + 0.03 * (i - (len(kinds) - 1) / 2)  # side by side, not on top of each other
                series[pol].append((kind, offset, rates, hits, delays))
    if plt is not None:
        _detection_figure(plt, out, policies, drawn, series, edges)

    # 2. False-alarm rate vs every uncertainty parameter the study varies, and every
    #    numeric kernel option its [env] section draws.
    numeric = [k for k in _UNCERTAINTY if k in cols] + sorted(
        k for k, kind in CONFIG_KINDS.items() if kind in ("float", "int") and k not in ENV_OWNED and k in cols
    )
    varied = [k for k in numeric if np.unique(cols[k][np.isfinite(cols[k])]).size > 1]
    varied = varied or [k for k in ("mass_mismatch",) if k in cols]
    fa = cols["outcome"] == "false_alarm"  # healthy episodes only (faulty ones end "premature")
    healthy_all = cols["healthy"]
    # A policy that never engages in any episode (noftc by construction) has a rate of 0
    # everywhere: said once, not drawn over the others. One that engages but never in a
    # healthy episode is drawn: its 0 and the Wilson bound say what the episodes resolve.
    engaged_any = np.isin(cols["outcome"], ("detected", "premature", "false_alarm"))
    engages = [p for p in policies if np.any((cols["policy"] == p) & engaged_any)]
    silent = [p for p in policies if p not in engages]
    fa_panels = []
    for unc in varied:
        unit = _UNITS.get(unc) or _kernel_unit(unc)
        edges = _bins(cols[unc])
        lines += [
            "",
            f"## False-alarm rate (over healthy episodes) vs {unc} ({unit})",
            "",
            f"| policy | {unc} ({unit}) | healthy episodes | false-alarm rate [95 % Wilson] |",
            "|---|---|---|---|",
        ]
        fa_series = []
        for i, pol in enumerate(policies):
            m = (cols["policy"] == pol) & healthy_all
            x = cols[unc][m]
            rates = _rate_by_bin(x, fa[m], edges)
            hits = [
                int(np.sum(fa[m] & _in_bin(x, lo, hi, edges))) for lo, hi in zip(edges[:-1], edges[1:], strict=True)
            ]
            lines += [
                f"| {pol} | {c:.4g} | {k} | {r:.3f} [{wilson(h, k)[0]:.3f}, {wilson(h, k)[1]:.3f}] |"
                for (c, r, k), h in zip(rates, hits, strict=True)
            ]
            if pol in engages:
                label = f"{pol} ({int(m.sum())} healthy)"
                fa_series.append((label, 1.0 + 0.03 * (i - (len(policies) - 1) / 2), rates, hits))
        fa_panels.append((unc, unit, edges, fa_series))
    if silent:
        lines += ["", f"Never engaged in any episode (false-alarm rate 0 throughout): {', '.join(silent)}."]
    if plt is not None:
        fig, axes = plt.subplots(1, len(fa_panels), figsize=(5.2 * len(fa_panels) + 1.6, 3.9), squeeze=False)
        for ax, (unc, unit, edges, fa_series) in zip(axes[0], fa_panels, strict=True):
            for label, offset, rates, hits in fa_series:
                _rate_plot(ax, rates, hits, label, offset)
            if _geometric(edges):
                _log_ticks(ax, edges)
            ax.set_xlabel(f"{unc} ({unit})")
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
        axes[0][0].set_ylabel("false-alarm rate, healthy episodes\n(95 % Wilson; hollow: < 10 episodes)")
        title = f"never engage, not drawn: {', '.join(silent)}" if silent else None
        if any(p[3] for p in fa_panels):
            axes[0][-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False,
                               title=title, title_fontsize=7)  # fmt: skip
        elif title:
            axes[0][-1].set_title(title, fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "false_alarms_vs_uncertainty.png", dpi=120, bbox_inches="tight")
        plt.close(fig)

    # 3. RMSE improvement of accommodation, paired with noftc on the same episodes.
    lines += ["", "## RMSE improvement of accommodation (faulty joint, paired with noftc)", ""]
    pngs = ["detection_vs_magnitude.png", "false_alarms_vs_uncertainty.png"]
    if "noftc" in policies and len(policies) > 1:
        base = {
            (e,): r for e, r, p in zip(cols["episode"], _faulty_rmse(cols), cols["policy"], strict=True) if p == "noftc"
        }
        lines += ["| policy | kind | episodes | median RMSE(noftc) / RMSE(policy) |", "|---|---|---|---|"]
        hists = []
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
                hists.append((pol, allr))
        if plt is not None:
            fig, ax = plt.subplots(figsize=(6.4, 4))
            for pol, allr in hists:
                ax.hist(np.log10(allr), bins=40, histtype="step", label=f"{pol} ({allr.size} faulty episodes)")
            ax.axvline(0.0, color="black", lw=0.8, ls=":")
            ax.set_xlabel("log10 RMSE(noftc) / RMSE(policy), faulty joint (> 0: accommodation helps)")
            ax.set_ylabel("faulty episodes")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper right", frameon=False)
            fig.tight_layout()
            fig.savefig(out / "rmse_improvement.png", dpi=120)
            plt.close(fig)
        pngs.append("rmse_improvement.png")
    else:
        lines.append("(needs `noftc` and another policy in the study)")
    if plt is not None:
        lines += ["", *(f"![]({p})" for p in pngs), ""]
    else:
        lines += ["", "(plots not drawn: matplotlib is not installed)", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def _detection_figure(
    plt: Any,
    out: Path,
    policies: list[str],
    drawn: list[str],
    series: dict[str, list[tuple[str, float, Any, list[int], Any]]],
    edges: np.ndarray,
) -> None:
    """detection_vs_magnitude.png: detection probability (top) and mean delay (bottom)
    vs magnitude, one column per policy that detects anything."""
    fig, axes = plt.subplots(2, len(drawn) or 1, figsize=(6.2 * max(1, len(drawn)), 6.6), sharex=True, squeeze=False)
    for col, pol in enumerate(drawn):
        for kind, offset, rates, hits, delays in series[pol]:
            _rate_plot(axes[0][col], rates, hits, kind, offset)
            if delays:
                ok = [d for d in delays if d[2] >= 3]
                axes[1][col].errorbar(
                    [d[0] * offset for d in ok],
                    [d[1] for d in ok],
                    yerr=np.array([[d[1] - d[3] for d in ok], [d[4] - d[1] for d in ok]]).reshape(2, -1),
                    fmt="o-",
                    ms=4,
                    capsize=2,
                    lw=1.0,
                    label=kind,
                )
    for col, pol in enumerate(drawn or policies[:1]):
        axes[0][col].set_title(f"{pol}", fontsize=9)
        axes[0][col].set_ylim(-0.02, 1.02)
        axes[1][col].set_xlabel("fault magnitude (x the kind's mid-range)")
        if _geometric(edges):
            _log_ticks(axes[1][col], edges)
        for ax in (axes[0][col], axes[1][col]):
            ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("detection probability\n(95 % Wilson; hollow: < 10 episodes)")
    axes[1][0].set_ylabel("mean detection delay (s), 95 % bootstrap CI\n(bins with >= 3 detections)")
    never = [p for p in policies if p not in drawn]
    title = f"never detects, not drawn: {', '.join(never)}" if never else None
    axes[0][-1].legend(
        fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False, title=title, title_fontsize=7
    )
    fig.tight_layout()
    fig.savefig(out / "detection_vs_magnitude.png", dpi=120, bbox_inches="tight")
    plt.close(fig)


def _faulty_rmse(cols: dict[str, Any]) -> np.ndarray:
    j = np.clip(cols["fault_joint"], 0, 2)
    stacked = np.stack([cols["rmse_q1"], cols["rmse_q2"], cols["rmse_q3"]], axis=1)
    return stacked[np.arange(j.size), j]
