"""The report's figures (matplotlib, Agg backend, PNG), after the paper's NewResult1-6.

Every function takes tables the stage made and a path, writes one PNG and returns the path.
SOC is drawn for the 4.4 kWh battery starting full, as in the paper's figures (the budget is
5 % of it), from SUMO's electricity at each segment exit.
"""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from pipeline.safeio import write_atomic
from pipeline.validate.strategies import STRATEGIES  # noqa: E402

_COLOURS = {"none_opt": "#7f7f7f", "average": "#1f77b4", "max": "#ff7f0e", "robust": "#2ca02c",
            "flow": "#9467bd", "depleting": "#d62728", "oracle": "#17becf", "shipped": "#000000",
            "hindsight": "#8c564b"}


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, dpi=90, format="png")
    plt.close(fig)
    write_atomic(path, buf.getvalue(), owned_magic=b"\x89PNG")  # no symlink followed, no foreign file replaced
    return path


def density_vs_ev(segs: list[str], density: np.ndarray, mean_x: np.ndarray, path: Path, n_budgets: int,
                  budget: float) -> Path:
    """NewResult1: mean EV fraction per segment over ``n_budgets`` budgets (bars, left axis)
    and the pedestrian density d_s (line, right axis, persons/h): a line drawn over the bars
    stays visible wherever the bars are tall, which a second set of bars did not."""
    fig, ax = plt.subplots(figsize=(8, 3.6))
    k = np.arange(len(segs))
    ax.bar(k, mean_x, 0.8, label=f"mean EV fraction x_s ({n_budgets} budgets in [0, {budget:g}] kWh)",
           color=_COLOURS["average"], alpha=0.8)
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("segment (in order along the routes from the origin)")
    ax.set_ylabel("mean EV fraction x_s (0-1)")
    ax2 = ax.twinx()
    ax2.plot(k, density, color="#d62728", marker="o", ms=3, lw=1.2, label="pedestrian density d_s")
    ax2.set_ylabel("pedestrian density d_s (persons/h)", color="#d62728")
    ax2.set_ylim(0, max(float(np.max(density)) if len(density) else 0.0, 1e-9) * 1.1)
    ax.set_title("Density vs duration of electric mode (Problem 1)")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=8, loc="upper right")
    return _save(fig, path)


def per_trip_exposure(summary: pd.DataFrame, names: list[str], labels: dict[str, str], path: Path,
                      title: str) -> Path | None:
    """Exposure (Σ NOx mg × d_s) per held-out trip, one bar per strategy in ``names``; None
    when no strategy has a non-zero exposure on any trip (nothing to draw)."""
    piv = summary.pivot_table(index="trip_id", columns="strategy", values="exposure_nox_density", aggfunc="first")
    names = [n for n in names if n in piv.columns]
    if not names or not (piv[names].fillna(0.0).to_numpy() > 0).any():
        return None
    fig, ax = plt.subplots(figsize=(8, 3.6))
    k = np.arange(len(piv))
    w = 0.8 / len(names)
    for j, name in enumerate(names):
        ax.bar(k - 0.4 + w * (j + 0.5), piv[name].fillna(0.0).to_numpy() / 1000.0, w, label=labels.get(name, name),
               color=_COLOURS.get(name, None))
    ax.set_xticks(k, [str(i + 1) for i in k], fontsize=8)
    ax.set_xlabel("held-out trip (oldest to newest)")
    ax.set_ylabel("exposure: NOx (g) × d_s (persons/h)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, path)


def soc_curves(seg: pd.DataFrame, trip_id: str, names: list[str], path: Path, capacity_kwh: float,
               budget: float, title: str) -> Path:
    """NewResult2 / NewResult5: SOC over time on one trip for several strategies."""
    fig, ax = plt.subplots(figsize=(8, 3.6))
    for name in names:
        s = seg[(seg["trip_id"] == trip_id) & (seg["strategy"] == name)]
        if s.empty:
            continue
        t = np.concatenate([[0.0], (s["t_exit"] - s["t_enter"].iloc[0]).to_numpy()])
        soc = 100.0 - 100.0 * np.concatenate([[0.0], s["energy_used_kwh"].to_numpy()]) / capacity_kwh
        ax.step(t, soc, where="post", label=STRATEGIES.get(name, name), color=_COLOURS.get(name))
    ax.axhline(100.0 - 100.0 * budget / capacity_kwh, ls="--", color="k", lw=0.8, label="budget used up")
    ax.set_xlabel("time since departure (s)")
    ax.set_ylabel("SOC (%)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, path)


def cumulative(seg: pd.DataFrame, trip_id: str, names: list[str], column: str, path: Path, ylabel: str,
               title: str) -> Path:
    """NewResult3 / NewResult4: a cumulative per-segment quantity along one trip."""
    fig, ax = plt.subplots(figsize=(8, 3.6))
    for name in names:
        s = seg[(seg["trip_id"] == trip_id) & (seg["strategy"] == name)]
        if s.empty:
            continue
        ax.plot(np.arange(1, len(s) + 1), s[column].cumsum().to_numpy(), label=STRATEGIES.get(name, name),
                color=_COLOURS.get(name))
    ax.set_xlabel("segments driven (count)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, path)


def route_bars(summary: pd.DataFrame, path: Path, labels: dict[str, str]) -> Path:
    """NewResult6: total clean-air factor per stored route, Problem 1 vs Problem 2, and the mean."""
    rt = summary.pivot_table(index="trip_id", columns="strategy", values="clean_air", aggfunc="first")
    rt = rt.reindex([k for k in labels if k in rt.index])
    fig, ax = plt.subplots(figsize=(8, 3.6))
    k = np.arange(len(rt) + 1)
    for off, name in ((-0.2, "average"), (0.2, "robust")):
        if name in rt:
            vals = np.append(rt[name].to_numpy(), rt[name].mean())
            ax.bar(k + off, vals, 0.4, label=STRATEGIES[name], color=_COLOURS[name])
    ax.set_xticks(k, [labels[i] for i in rt.index] + ["mean"], fontsize=8)
    ax.set_ylabel("clean-air factor Σ d_s x_s (persons/h)")
    ax.set_title("Expected (P1) vs robust (P2) energy constraint on the stored routes")
    ax.legend(fontsize=8)
    return _save(fig, path)


def reduction_box(summary: pd.DataFrame, against: str, column: str, path: Path, title: str) -> Path | None:
    """Per-trip exposure reduction of every strategy against one reference (box plot); None
    when the reference's exposure is 0 on every trip (no reduction is defined: no empty frame)."""
    ref = summary[summary["strategy"] == against].set_index("trip_id")[column]
    data, names = [], []
    for name in list(STRATEGIES) + [s for s in dict.fromkeys(summary["strategy"]) if s not in STRATEGIES]:
        if name == against or name not in set(summary["strategy"]):
            continue
        v = summary[summary["strategy"] == name].set_index("trip_id")[column].reindex(ref.index)
        ok = (ref > 0) & v.notna()
        data.append(100.0 * (1.0 - v[ok] / ref[ok]).to_numpy())
        names.append(STRATEGIES.get(name, name).split(" (")[0])
    if not any(len(d) for d in data):
        return None
    fig, ax = plt.subplots(figsize=(8, 3.6))
    ax.boxplot(data, showfliers=True)
    ax.set_xticks(np.arange(1, len(names) + 1), names, fontsize=8)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_ylabel("exposure reduction per trip (%)")
    ax.set_title(title)
    return _save(fig, path)


def static_map(lines: list[tuple[np.ndarray, float]], dens: list[tuple[np.ndarray, float]], net: list[np.ndarray],
               path: Path, title: str) -> Path:
    """The map as a PNG (fallback and screenshot): the road network in light grey, pedestrian
    density as blue width, the segments driven coloured by EV fraction."""
    # matplotlib: start-up time; only the figures need it
    from matplotlib.collections import LineCollection

    fig, ax = plt.subplots(figsize=(8, 6.5))
    if net:
        ax.add_collection(LineCollection(net, colors="#cccccc", linewidths=0.6))
    if dens:
        dmax = max(d for _, d in dens) or 1.0
        ax.add_collection(LineCollection([c for c, _ in dens], colors="#3b4cc0",
                                         linewidths=[0.5 + 7.0 * d / dmax for _, d in dens], alpha=0.3))
    if lines:
        lc = LineCollection([c for c, _ in lines], cmap="RdYlGn", linewidths=2.2)
        lc.set_array(np.array([x for _, x in lines]))
        lc.set_clim(0.0, 1.0)
        ax.add_collection(lc)
        fig.colorbar(lc, ax=ax, label="EV fraction (Average-Forecast, realised)", shrink=0.8)
    ax.autoscale()
    pts = [c for c, _ in lines] or net
    if pts:
        ax.set_aspect(1.0 / np.cos(np.radians(float(np.concatenate(pts)[:, 1].mean()))))
    ax.set_xlabel("longitude (°)")
    ax.set_ylabel("latitude (°); blue width: d_s (persons/h)")
    ax.set_title(title)
    return _save(fig, path)
