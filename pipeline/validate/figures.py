"""The report's figures (matplotlib, Agg backend, PNG), after the paper's NewResult1-6.

Every function takes tables the stage made and a path, writes one PNG and returns the path.
SOC is drawn for the 4.4 kWh battery starting full, as in the paper's figures (the budget is
5 % of it), from SUMO's electricity at each segment exit.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from pipeline.validate.strategies import STRATEGIES  # noqa: E402

_COLOURS = {"none_opt": "#7f7f7f", "average": "#1f77b4", "max": "#ff7f0e", "robust": "#2ca02c",
            "flow": "#9467bd", "depleting": "#d62728", "oracle": "#17becf"}


def _save(fig, path: Path) -> Path:
    import io

    from pipeline.safeio import write_atomic

    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, dpi=90, format="png")
    plt.close(fig)
    write_atomic(path, buf.getvalue(), owned_magic=b"\x89PNG")  # no symlink followed, no foreign file replaced
    return path


def density_vs_ev(segs: list[str], density: np.ndarray, mean_x: np.ndarray, path: Path, n_budgets: int,
                  budget: float) -> Path:
    """NewResult1: normalised density and mean EV fraction per segment over ``n_budgets`` budgets."""
    fig, ax = plt.subplots(figsize=(8, 3.6))
    k = np.arange(len(segs))
    dn = density / density.max() if len(density) and density.max() > 0 else density
    ax.bar(k - 0.2, dn, 0.4, label="normalised pedestrian density d_s", color="#bbbbbb")
    ax.bar(k + 0.2, mean_x, 0.4, label=f"mean EV fraction x_s ({n_budgets} budgets in [0, {budget:g}] kWh)",
           color=_COLOURS["average"])
    ax.set_xlabel("segment (in order along the routes from the origin)")
    ax.set_ylabel("normalised value")
    ax.set_title("Density vs duration of electric mode (Problem 1)")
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
    ax.set_xlabel("segments driven")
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
    ax.set_ylabel("clean-air factor Σ d_s x_s")
    ax.set_title("Expected (P1) vs robust (P2) energy constraint on the stored routes")
    ax.legend(fontsize=8)
    return _save(fig, path)


def reduction_box(summary: pd.DataFrame, against: str, column: str, path: Path, title: str) -> Path:
    """Per-trip exposure reduction of every strategy against one reference (box plot)."""
    ref = summary[summary["strategy"] == against].set_index("trip_id")[column]
    data, names = [], []
    for name in STRATEGIES:
        if name == against or name not in set(summary["strategy"]):
            continue
        v = summary[summary["strategy"] == name].set_index("trip_id")[column].reindex(ref.index)
        ok = (ref > 0) & v.notna()
        data.append(100.0 * (1.0 - v[ok] / ref[ok]).to_numpy())
        names.append(STRATEGIES[name].split(" (")[0])
    fig, ax = plt.subplots(figsize=(8, 3.6))
    if data:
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
    ax.set_xlabel("longitude")
    ax.set_ylabel("latitude (blue width: pedestrian density)")
    ax.set_title(title)
    return _save(fig, path)
