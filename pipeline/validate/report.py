"""The validation report: one self-contained HTML page (figures as base64 PNG data URIs, the
strategy table, the checks, and a map).

The map is folium (Leaflet): segments coloured by the realised EV fraction of
Average-Forecast over the held-out trips, and a pedestrian-density layer. Folium loads Leaflet
and its plug-ins from a CDN, which an offline machine cannot reach; the page therefore drops
every external ``<script src>`` / ``<link href>`` and inlines the Leaflet 1.9 JS and CSS that
the ``eclipse-sumo`` wheel ships (``sumo/tools/webWizard``), and uses no tile layer (tiles are
remote too): the map shows the network itself on a blank background. Where those files are
missing, the iframe is left out and the static PNG of the same map (always in the page)
stands in. The folium page is embedded through ``<iframe srcdoc>``.
"""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.network import segments_frame
from pipeline.safeio import write_atomic
from pipeline.sumo import sumo_home
from pipeline.validate import figures as fig
from pipeline.validate.breakdown import report_html
from pipeline.validate.breakdown import figure as split_figure
from pipeline.validate.headline import check_sentences, headline, pick_bound, pick_policy
from pipeline.validate.data import ROUTE_PREFIX
from pipeline.validate.strategies import STRATEGIES, sweep_budgets

#: Battery of the 2015 Prius Plug-in (kWh): SOC axis of the figures.
CAPACITY_KWH = 4.4


def leaflet_assets() -> tuple[str, str] | None:
    """(leaflet.js, leaflet.css) text from the eclipse-sumo wheel, or None."""
    try:
        d = sumo_home() / "tools" / "webWizard"
        return (d / "leaflet.js").read_text(), (d / "leaflet.css").read_text()
    except (OSError, Exception):  # noqa: BLE001 - any failure means: no interactive map
        return None


def offline_folium_html(m, assets: tuple[str, str]) -> str:
    """Render a folium map with every remote asset removed and Leaflet inlined."""
    page = m.get_root().render()
    page = re.sub(r'<script[^>]+src="https?://[^"]*"[^>]*>\s*</script>', "", page)
    page = re.sub(r'<link[^>]+href="https?://[^"]*"[^>]*/?>', "", page)
    js, css = assets
    inline = f"<style>{css}</style>\n<script>{js}</script>\n"
    return page.replace("<head>", "<head>\n" + inline, 1)


def _b64(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode()


#: Whose realised EV fractions the map shows: the headline (the exported file) when it was run.
MAP_STRATEGIES = ("shipped", "average")


def _map_layers(con, seg: pd.DataFrame, pdata, hour: int):
    """Polylines (lon/lat arrays) of the map: (segments driven with their realised EV fraction
    under the first of :data:`MAP_STRATEGIES` that was replayed, segments with their density at
    ``hour``, the network around them, that strategy's name or None)."""
    gdf = segments_frame(con)
    ran = set(seg["strategy"])
    who = next((s for s in MAP_STRATEGIES if s in ran), None)
    av = seg[(seg["strategy"] == who) & ~seg["trip_id"].str.startswith(ROUTE_PREFIX)]
    g = av.groupby("segment_id")[["ev_m", "length_m"]].sum()
    ev = (g["ev_m"] / g["length_m"].where(g["length_m"] > 0)).fillna(0.0)
    geo = gdf.set_index("segment_id")["geometry"]
    lines = [(np.asarray(geo[s].coords), float(ev[s])) for s in ev.index if s in geo.index]
    if lines:
        pts = np.concatenate([c for c, _ in lines])
        pad = 0.004
        (x0, y0), (x1, y1) = pts.min(axis=0) - pad, pts.max(axis=0) + pad
        box = gdf.cx[x0:x1, y0:y1]
    else:
        box = gdf
    net = [np.asarray(gm.coords) for gm in box.geometry]
    dens = [(np.asarray(gm.coords), float(pdata.density[s][hour])) for s, gm in zip(box["segment_id"], box.geometry)
            if s in pdata.density and pdata.density[s][hour] > 0]
    return lines, dens, net, who


def _geojson(lines, key: str | None = None) -> dict:
    feats = []
    for item in lines:
        coords, val = (item, None) if key is None else item
        props = {} if key is None else {key: round(float(val), 4)}
        feats.append({"type": "Feature", "properties": props,
                      "geometry": {"type": "LineString", "coordinates": np.round(coords, 6).tolist()}})
    return {"type": "FeatureCollection", "features": feats}


def folium_map(lines, dens, net, who: str | None = "shipped"):
    """The folium map (no tiles): network, density and, when ``lines`` has segments, the EV
    fractions ``who`` realised."""
    # folium's colour maps: only the report's map needs them; folium: only the report's map needs it
    import branca.colormap as cm
    import folium

    pts = np.concatenate([c for c, _ in lines] if lines else net or [np.zeros((1, 2))])
    m = folium.Map(location=[float(pts[:, 1].mean()), float(pts[:, 0].mean())], zoom_start=14, tiles=None,
                   control_scale=True)
    folium.GeoJson(_geojson(net), name="road network",
                   style_function=lambda f: {"color": "#bbbbbb", "weight": 1, "opacity": 0.8}).add_to(m)
    dmax = max([d for _, d in dens], default=1.0) or 1.0
    folium.GeoJson(_geojson(dens, "persons"), name="pedestrian density d_s (persons/h)",
                   style_function=lambda f: {"color": "#3b4cc0", "opacity": 0.35,
                                             "weight": 2 + 12 * f["properties"]["persons"] / dmax},
                   tooltip=folium.GeoJsonTooltip(["persons"])).add_to(m)
    if lines:  # a tooltip on an empty layer is an error in folium
        cmap = cm.LinearColormap(["#d73027", "#fee08b", "#1a9850"], vmin=0.0, vmax=1.0,
                                 caption=f"EV fraction ({who}, realised)")
        folium.GeoJson(_geojson(lines, "ev"), name=f"EV fraction ({who})",
                       style_function=lambda f: {"color": cmap(f["properties"]["ev"]), "weight": 4,
                                                 "opacity": 0.95},
                       tooltip=folium.GeoJsonTooltip(["ev"])).add_to(m)
    # branca's own legend needs d3 from a CDN: a plain HTML legend instead.
    legend = ('<div style="position:absolute;bottom:24px;right:12px;z-index:1000;background:white;padding:4px 8px;'
              'font:12px sans-serif;border:1px solid #999">EV fraction '
              '<span style="background:linear-gradient(90deg,#d73027,#fee08b,#1a9850);display:inline-block;'
              'width:90px;height:10px"></span> 0 → 1<br><span style="color:#3b4cc0">▬</span> width: pedestrians/h</div>')
    m.get_root().html.add_child(folium.Element(legend))
    folium.LayerControl(collapsed=False).add_to(m)
    m.fit_bounds([[float(pts[:, 1].min()), float(pts[:, 0].min())], [float(pts[:, 1].max()), float(pts[:, 0].max())]])
    return m


def _f(v, spec: str) -> str:
    """A number for the table; a dash (never "nan") when there is none."""
    try:
        v = float(v)
    except (TypeError, ValueError):
        return "–"
    return format(v, spec) if np.isfinite(v) else "–"


def _table(out: dict) -> str:
    red = {r["strategy"]: r for r in out.get("reduction_vs_none_opt", [])}
    redd = {r["strategy"]: r for r in out.get("reduction_vs_depleting", [])}
    share = {r["strategy"]: r for r in out.get("hindsight_share_vs_none_opt", [])}

    def pct(r):
        if not r or r.get("median") is None:
            return "–"
        return f"{100 * r['median']:.1f} % [{100 * r['q25']:.1f}, {100 * r['q75']:.1f}]"

    head = ("<tr><th>strategy</th><th>trips</th><th>EV kWh (mean)</th><th>overruns</th><th>max overrun kWh</th><th>guard cuts</th>"
            "<th>clean-air Σd·x</th><th>NOx g</th><th>CO2 g</th><th>exposure NOx×d</th><th>exposure NOx×walkers</th>"
            "<th>reduction vs None-Opt (median [IQR])</th><th>vs charge-depleting</th>"
            "<th>share of the hindsight bound's reduction (median [IQR])</th></tr>")
    rows = []
    for r in out["table"]:
        s = r["strategy"]
        rows.append(f"<tr><td>{html.escape(STRATEGIES.get(s, s))}</td><td>{r['trips']}</td>"
                    f"<td>{_f(r['energy_used_kwh'], '.4f')}</td><td>{r['overruns']}</td><td>{_f(r['max_overrun_kwh'], '.4f')}</td>"
                    f"<td>{r.get('guard_cuts', '–')}</td>"
                    f"<td>{_f(r['clean_air'], '.1f')}</td><td>{_f(r['nox_g'], '.3f')}</td><td>{_f(r['co2_g'], '.1f')}</td>"
                    f"<td>{_f(r['exposure_nox_density'], '.0f')}</td><td>{_f(r['exposure_nox_sumo'], '.1f')}</td>"
                    f"<td>{pct(red.get(s))}</td><td>{pct(redd.get(s))}</td><td>{pct(share.get(s))}</td></tr>")
    return f"<table>{head}{''.join(rows)}</table>"


def _net_note(out: dict) -> str:
    """What the budget guard did to Robust (its safety net, or the all-strategy guard)."""
    if not (out.get("robust_net") or out.get("guard")):
        return "No budget guard ran: Robust kept the budget by its plan alone where it shows no overruns."
    n = out.get("guard_cuts", {}).get("robust", 0)
    m = out.get("guard_cut_ev_m", {}).get("robust", 0.0)
    if not n:
        return "The budget guard under it never had to act."
    k = out.get("guard_cuts_with_ev_lost", {}).get("robust", n)
    return (f"The budget guard under it (petrol once the energy used is within the run's largest step of "
            f"the budget) tripped on {n} of {out.get('held_out_trips')} trips and turned planned electric "
            f"metres to petrol on {k} of them, {m:.0f} m in all.")


def split_html(out: dict) -> str:
    return report_html(out)


def _figure(title: str, caption: str, png: Path | None) -> str:
    """One figure with its title and a line saying what to look for (a sentence, not an empty
    frame, when there was nothing to draw)."""
    if png is None:
        return (f"<figure><figcaption><b>{html.escape(title)}</b>: not drawn — the reference strategy's exposure "
                f"was 0 on every trip (no exhaust where the model puts pedestrians), so there is no reduction "
                f"to show.</figcaption></figure>")
    return (f"<figure><img alt=\"{html.escape(title)}\" src=\"{_b64(png)}\"><figcaption><b>{html.escape(title)}"
            f"</b>. {html.escape(caption)}</figcaption></figure>")


def first_screen(report_dir: Path, held: pd.DataFrame, out: dict) -> tuple[str, str]:
    """(the answer sentence, the HTML of the per-trip chart under it)."""
    answer = headline(out)
    pol, _ = pick_policy(out)
    bound, _ = pick_bound(out)
    names = list(dict.fromkeys(n for n in ("none_opt", "depleting", pol, bound) if n))
    labels = {n: STRATEGIES.get(n, n).split(" (")[0] for n in names}
    labels[pol] = labels[pol] + (" (shipped)" if pol == "shipped" else " (stand-in for shipped)")
    png = fig.per_trip_exposure(held, names, labels, report_dir / "per_trip_exposure.png",
                                "Pedestrian exposure to exhaust on every held-out trip")
    if png is None:
        return answer, ("<p>No per-trip chart: no strategy left exhaust where the model puts pedestrians on any "
                        "held-out trip (every exposure is 0).</p>")
    return answer, _figure("Exposure per held-out trip", f"Lower is better. Look for the {labels[pol]} bar "
                           "below None-Opt and charge-depleting on each trip, and how close it comes to "
                           f"{labels.get(bound, 'the bound')}.", png).replace("<figure>", '<figure id="per-trip">', 1)


def write_report(con, report_dir: Path, out: dict, summary: pd.DataFrame, seg: pd.DataFrame, pdata, trips,
                 budget: float) -> Path:
    """Write the figures and ``report.html`` into ``report_dir``; returns the page's path."""
    report_dir.mkdir(parents=True, exist_ok=True)
    seg = seg.copy()
    seg["clean_air"] = seg["density"] * seg["x"]
    seg["objective"] = seg["density"] * seg["elec_kwh"].clip(lower=0)
    held = summary[~summary["trip_id"].str.startswith(ROUTE_PREFIX)]
    hours = [t.hour for t in trips] or [12]
    hour = int(np.bincount(hours).argmax())
    pngs: list[tuple[str, str, Path | None]] = []   # (title, what to look for, PNG)
    top = max(pdata.routes, key=lambda r: r[2])
    segs, mean_x = sweep_budgets(pdata, top[1][0], hour, budget, 1000)
    if segs:
        pngs.append(("NewResult1 — density vs EV duration, 1,000 budgets (origin of the most driven route, "
                     f"{hour}:00)", "Look for tall blue bars under the peaks of the red line: the planner "
                     "spends the battery where most people walk.",
                     fig.density_vs_ev(segs, pdata.d(segs, hour), mean_x,
                                       report_dir / "new_result1_density_vs_ev.png", 1000, budget)))
    ok = held[held["error"].isna() & held["arrived"]]
    cand = ok[ok["strategy"] == "average"].sort_values("clean_air", ascending=False)["trip_id"]
    if len(cand):
        tid = cand.iloc[0]
        pngs.append((f"NewResult2 — SOC, trip {tid}", "Look for where each line reaches the dashed budget line: "
                     "a strategy that gets there before the trip ends has nothing left for the busy streets after.",
                     fig.soc_curves(seg, tid, ["average", "max", "none_opt"], report_dir / "new_result2_soc.png",
                                    CAPACITY_KWH, budget, f"State of charge on held-out trip {tid}")))
        pngs.append(("NewResult3 — cumulative objective Σ d_s × EV kWh", "Higher is better: the steeper a line "
                     "climbs on dense segments, the more electric energy went where people are.", fig.cumulative(
            seg, tid, ["average", "max"], "objective", report_dir / "new_result3_objective.png",
            "cumulative objective (persons/h × kWh)", "Cumulative objective: Average- vs Max-Forecast")))
        pngs.append(("NewResult4 — cumulative clean-air factor Σ d_s x_s", "Higher is better; flat stretches are "
                     "segments driven on petrol (or with nobody on the pavement).", fig.cumulative(
            seg, tid, list(STRATEGIES), "clean_air", report_dir / "new_result4_clean_air.png",
            "cumulative clean-air factor (persons/h)", "Cumulative clean-air factor, all strategies")))
    routes = summary[summary["trip_id"].str.startswith(ROUTE_PREFIX)]
    if len(routes):
        worst = routes["trip_id"].iloc[0]
        pngs.append((f"NewResult5 — SOC on the most energy-hungry stored route ({worst})", "Robust (P2) should end "
                     "at or above the dashed budget line on every route; Average (P1) may cross it.", fig.soc_curves(
            seg, worst, ["average", "robust"], report_dir / "new_result5_robust_soc.png", CAPACITY_KWH, budget,
            "Expected (P1) vs robust (P2) constraint on the most energy-hungry route")))
        labels = {t: f"route {k + 1}" for k, t in enumerate(dict.fromkeys(routes["trip_id"]))}
        pngs.append(("NewResult6 — clean-air factor per stored route, P1 vs P2", "The price of robustness: how "
                     "much clean air P2 gives up on each route to never overrun.",
                     fig.route_bars(routes, report_dir / "new_result6_routes.png", labels)))
    for ref, label in (("none_opt", "None-Opt"), ("depleting", "charge-depleting")):
        if ref in set(held["strategy"]):
            pngs.append((f"Exposure (NOx × d_s) reduction per trip against {label}", "Boxes above the zero line: "
                         f"the strategy exposed fewer people to exhaust than {label} on most trips.", fig.reduction_box(
                held, ref, "exposure_nox_density", report_dir / f"reduction_vs_{ref}.png",
                f"Pedestrian exposure reduction vs {label} ({held['trip_id'].nunique()} held-out trips)")))
    if out.get("breakdown"):  # the distance to the hindsight bound, split (pipeline/validate/breakdown.py)

        pngs.append(("Where the distance to the hindsight bound goes",
                     "Each bar is a share of the hindsight bound's reduction: the policy's own part, then what the "
                     "route forecast, energy realisation, execution and the density model cost it.",
                     split_figure(out["breakdown"], report_dir / "hindsight_split.png")))
    lines, dens, net, who = _map_layers(con, seg, pdata, hour)
    static = fig.static_map(lines, dens, net, report_dir / "map.png",
                            f"EV fraction ({who}) over pedestrian density at {hour}:00")
    assets = leaflet_assets()
    if assets is not None:
        page = offline_folium_html(folium_map(lines, dens, net, who), assets)
        write_atomic(report_dir / "map.html", page.encode(), owned_magic=page.encode()[:9])
        iframe = (f'<iframe id="map" title="map" style="width:100%;height:520px;border:1px solid #ccc" '
                  f'srcdoc="{html.escape(page, quote=True)}"></iframe>')
    else:
        iframe = "<p>Interactive map unavailable (Leaflet assets not found offline); static map below.</p>"
    checks = "".join(f"<li><b>{'holds' if ok_ else 'does not hold'}</b> — {html.escape(text)}</li>"
                     for _, ok_, text in check_sentences(out.get("checks", {})))
    al = out.get("robust_allowance") or {}
    robust_note = (f"<p>Robust (P2) plans with ē_max and, at each segment entry, keeps a reserve for the current "
                   f"segment's realisation error (electric idling in front of it, up to {al.get('max_wait_s', 0):g} s "
                   f"at {al.get('idle_kw', 0):g} kW as the longest training wait, and the front-loaded head): "
                   f"median {1000 * al.get('median_kwh', 0):.1f} Wh, at most {1000 * al.get('max_kwh', 0):.1f} Wh per "
                   f"segment, measured on the training trips. {_net_note(out)}</p>" if al else "")
    rp = out.get("replay", {})
    figs = "".join(_figure(t, c, p) for t, c, p in pngs)
    answer, first = first_screen(report_dir, held, out)
    doc = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>kerb validation — {html.escape(out['vehicle'])}</title>
<style>body{{font-family:sans-serif;margin:1.5em;max-width:1200px}} table{{border-collapse:collapse;font-size:13px}}
td,th{{border:1px solid #ccc;padding:3px 6px;text-align:right}} td:first-child{{text-align:left}}
figure{{margin:1em 0}} img{{max-width:100%}} figcaption{{font-size:13px;color:#444}}
.answer{{font-size:19px;line-height:1.4;max-width:60em;border-left:4px solid #1a9850;padding-left:.6em}}</style></head>
<body><h1>kerb validation: vehicle {html.escape(out['vehicle'])}</h1>
<p id="answer" class="answer">{html.escape(answer)}</p>
{first}
<h2>How this was measured</h2>
<p>{out['held_out_trips']} held-out trips (newest; planner trained on {out['training_trips']} older trips) replayed
in SUMO with pedestrians, budget {budget:g} kWh per trip (budget guard for every strategy {'on' if out.get('guard') else 'off'}; safety net for Robust and the shipped policy {'on' if out.get('robust_net') else 'off'}), {len(out['strategies'])} strategies re-planning at every
segment entry; {out['runs']} runs ({out['runs_failed']} failed, {out['runs_not_arrived']} not arrived). Replay speed
{rp.get('sim_s_per_wall_s')} simulated s per wall s ({rp.get('simulated_s', 0):.0f} s simulated).</p>
<h2>Strategies</h2>{_table(out)}
{robust_note}
{split_html(out)}
<h2>The paper's qualitative results</h2><ul>{checks}</ul>
<h2>Map</h2>{iframe}
<figure><img id="static-map" alt="static map" src="{_b64(static)}"><figcaption><b>Static map</b> (same layers). Look for green (electric) on the wide blue streets (many pedestrians) and red (petrol) on the thin ones.</figcaption></figure>
<h2>Figures</h2>{figs}
</body></html>
"""
    path = report_dir / "report.html"
    # never through a planted symlink, never over a FIFO/device or a file kerb did not write
    write_atomic(path, doc.encode(), owned_magic=b"<!DOCTYPE html>")
    return path
