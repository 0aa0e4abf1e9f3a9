"""Ground truth of a simulated history, as Parquet tables in ``<out>/truth/``.

* ``segments.parquet`` - per trip the true segment sequence: ``trip_id, seq, segment_id,
  fraction`` (the share of the segment driven: below 1 only on the first and last segment of
  a trip, where the car departs and arrives), ``observed_fraction`` (the share driven between
  the first and the last GPS fix that ingest keeps: what a map matcher can see; 0 on segments
  driven before the first or after the last fix), ``t_enter, t_exit`` (UTC; the steps whose motion ends on the segment span
  ``(t_enter, t_exit]``, so consecutive segments tile the trip and integrating the CAN pack
  power over that interval gives ``elec_kwh``), ``mode`` (``ev`` / ``ice``), ``elec_kwh``
  (electricity drawn), ``ev_kwh`` (= ``elec_kwh`` when driven electrically, else null: the true
  EV energy of the traversal), exhaust ``co2_mg, nox_mg``, ``fuel_mg``, ``pmx_mg`` (HBEFA4's
  PMx includes brake and tyre wear, so it is not zero in EV mode; CO2, NOx and fuel are),
  ``dist_m``.
* ``trips.parquet`` - one row per trip (route, times, energy, files, counts).
* ``routes.parquet`` - the habitual routes (SUMO edges and segments, configured frequency).
* ``gps_artefacts.parquet`` - every injected GPS artefact: file, line, kind, whether ingest
  must quarantine it and the reason it should give.
* ``steps.parquet`` - every SUMO step of the car (position, speed, energy, segment).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import shapely

from pipeline.simulate.gps import QUARANTINED_KINDS


def _utc(t: np.ndarray) -> pd.Series:
    return pd.to_datetime(np.round(np.asarray(t, dtype=float) * 1e6).astype("int64"), unit="us", utc=True)


def segment_runs(steps: pd.DataFrame, modes: dict, dt: float, successors: dict | None = None,
                 lengths: dict | None = None, geometry: dict | None = None,
                 observed: tuple[float, float] | None = None) -> pd.DataFrame:
    """Collapse a trip's steps into its true segment sequence (see module docstring).

    Some segments hold no step end: one shorter than a step's travel, and the OSM connectors
    inside a joined junction, which have no SUMO edge of their own (the car drives them on the
    junction's internal lanes and the tails of the edges around it). With the network's
    ``successors`` (segment -> set of next segments) they are put back: where two consecutive
    observed segments are not successors, a chain of at most :data:`MAX_SKIPPED` segments
    joining them is inserted with ``n_steps = 0``, ``t_enter = t_exit`` = the time the next
    segment was entered, and null amounts (their energy is booked in the neighbouring steps).
    Of the chains no longer than the car drove around the gap, the one nearest the car's
    positions is taken when ``geometry`` is given (junctions often offer two connectors), else
    the shortest.

    Parameters
    ----------
    steps : pandas.DataFrame
        One trip's steps (:data:`pipeline.simulate.drive.STEP_COLUMNS`).
    modes : dict
        segment_id -> True when driven electrically.
    dt : float
        Step length (s).
    successors : dict, optional
        segment_id -> set of next segment ids (``segment_successors``).
    lengths : dict, optional
        segment_id -> length (m).
    geometry : dict, optional
        segment_id -> shapely LineString in WGS84 (lon, lat).
    observed : (float, float), optional
        First and last time (epoch s) a GPS fix saw the car (:func:`observed_span`): gives
        ``observed_fraction``, the share of each segment driven in that span (what a map
        matcher can know of), next to ``fraction``, the share driven at all.
    """
    cols = ["trip_id", "seq", "segment_id", "fraction", "observed_fraction", "t_enter", "t_exit", "mode", "elec_kwh", "ev_kwh",
            "co2_mg", "nox_mg", "pmx_mg", "fuel_mg", "dist_m", "n_steps", "ev_steps"]
    if steps.empty:
        return pd.DataFrame(columns=cols)
    seg = steps["segment_id"].fillna("\0").to_numpy()
    new = np.r_[True, seg[1:] != seg[:-1]]
    run = np.cumsum(new) - 1
    g = steps.assign(run=run, dist=steps["speed_ms"] * dt).groupby("run", sort=True)
    out = pd.DataFrame({
        "trip_id": g["trip_id"].first(),
        "segment_id": g["segment_id"].first(),
        "t_enter": _utc(g["t"].first().to_numpy() - dt),
        "t_exit": _utc(g["t"].last().to_numpy()),
        "elec_kwh": g["elec_wh"].sum().to_numpy() / 1000.0,
        "co2_mg": g["co2_mg"].sum().to_numpy(),
        "nox_mg": g["nox_mg"].sum().to_numpy(),
        "pmx_mg": g["pmx_mg"].sum().to_numpy(),
        "fuel_mg": g["fuel_mg"].sum().to_numpy(),
        "dist_m": g["dist"].sum().to_numpy(),
        "n_steps": g.size().to_numpy(),
        "ev_steps": g["ev"].sum().to_numpy(),
    })
    out["_run"] = np.arange(len(out), dtype=float)
    track = _Track(steps, run, geometry) if geometry else None
    if successors:
        out = _insert_skipped(out, successors, lengths or {}, track)
    lengths = lengths or {}
    out["fraction"] = _shares(out, run, track, lengths, 0, float(steps["speed_ms"].iloc[0]) * dt, len(steps) - 1)
    if observed is None:
        out["observed_fraction"] = out["fraction"]
    else:
        t = steps["t"].to_numpy(dtype=float)
        k0 = min(int(np.searchsorted(t, observed[0] - 1e-6)), len(t) - 1)
        k1 = max(int(np.searchsorted(t, observed[1] + 1e-6)) - 1, k0)
        out["observed_fraction"] = _shares(out, run, track, lengths, k0, 0.0, k1)
    out["mode"] = ["ev" if modes.get(s, False) else "ice" for s in out["segment_id"]]
    out["ev_kwh"] = out["elec_kwh"].where(out["mode"] == "ev")
    out["seq"] = np.arange(len(out))
    return out[cols].reset_index(drop=True)


#: Longest chain of step-less segments put back between two observed ones (a joined junction
#: can hold several OSM connectors in a row).
MAX_SKIPPED = 4
#: Slack (m) on the distance driven around a gap that a put-back chain may be long.
CHAIN_SLACK_M = 30.0


class _Track:
    """The car's positions of one trip in a local metric frame, and segment shapes in it."""

    def __init__(self, steps: pd.DataFrame, run: np.ndarray, geometry: dict):
        lon, lat = steps["lon"].to_numpy(dtype=float), steps["lat"].to_numpy(dtype=float)
        self.lon0, self.lat0 = float(np.mean(lon)), float(np.mean(lat))
        # equirectangular about the trip's centre: < 0.1 % error over a city, plenty for metres
        self.kx, self.ky = 111_320.0 * np.cos(np.radians(self.lat0)), 110_540.0
        self.xy = self._xy(np.column_stack([lon, lat]))
        self.run = run
        self.geometry = geometry

    def _xy(self, ll: np.ndarray) -> np.ndarray:
        return np.column_stack([(ll[:, 0] - self.lon0) * self.kx, (ll[:, 1] - self.lat0) * self.ky])

    def path(self, run_a: int, run_b: int):
        """The car's polyline from the last position before run ``run_a`` to the end of ``run_b``."""
        idx = np.flatnonzero((self.run >= run_a) & (self.run <= run_b))
        lo = max(int(idx[0]) - 1, 0)
        pts = self.xy[lo: int(idx[-1]) + 1]
        return shapely.LineString(pts) if len(pts) > 1 else shapely.Point(pts[0])

    def offset(self, segment: str, k: int, length_m: float) -> float | None:
        """Metres along ``segment`` (of ``length_m``) of the car's position at step row ``k``."""
        geom = self.geometry.get(segment)
        if geom is None:
            return None
        line = shapely.LineString(self._xy(shapely.get_coordinates(geom)))
        if line.length <= 0:
            return None
        return float(line.project(shapely.Point(self.xy[k]))) * length_m / line.length

    def _line(self, segment: str):
        geom = self.geometry.get(segment)
        return None if geom is None else shapely.LineString(self._xy(shapely.get_coordinates(geom)))

    def fit(self, segment: str, path) -> tuple[float, float]:
        """Mean and largest distance (m) from points every ~2 m along ``segment`` to ``path``."""
        line = self._line(segment)
        if line is None:
            return np.inf, np.inf
        d = shapely.distance(self._samples(line), path)
        return float(np.mean(d)), float(np.max(d))

    @staticmethod
    def _samples(line):
        return shapely.line_interpolate_point(line, np.linspace(0.0, line.length, max(2, int(np.ceil(line.length / 2.0)) + 1)))

    def cost(self, a: str, chain: list[str], b: str, path) -> float:
        """How far (m) the route a -> chain -> b and the car's ``path`` lie apart.

        Both ways: the mean distance from points every ~2 m along the chain to the path, plus
        the mean distance from the path's positions to the route (a chain that fits but leaves
        part of the drive unexplained is no better than one that explains it).
        """
        lines = [self._line(s) for s in chain]
        if any(x is None for x in lines):
            return np.inf
        pts = [self._samples(x) for x in lines]
        there = float(np.mean(shapely.distance(np.concatenate(pts), path)))
        route = shapely.union_all([x for x in [self._line(a), *lines, self._line(b)] if x is not None])
        back = float(np.mean(shapely.distance(shapely.points(shapely.get_coordinates(path)), route)))
        return there + back


def _shares(runs: pd.DataFrame, run: np.ndarray, track: _Track | None, lengths: dict,
            k0: int, back_m: float, k1: int) -> np.ndarray:
    """Share of each segment the car drove between step rows ``k0`` and ``k1``.

    The stretch starts ``back_m`` metres before the car's position at step ``k0`` and ends at
    its position at ``k1`` (both projected onto the segment's geometry): segments before and
    after it get 0, the two it starts and ends on their part, the rest 1. Without geometry the
    end segments count whole.
    """
    share = np.zeros(len(runs))
    row_run = runs["_run"].to_numpy()
    r0 = int(np.flatnonzero(row_run == run[k0])[0])
    r1 = int(np.flatnonzero(row_run == run[k1])[0])
    share[r0: r1 + 1] = 1.0
    if track is None:
        return share
    ids = runs["segment_id"].tolist()
    lo = hi = None
    for r, k in ((r0, k0), (r1, k1)):
        s = ids[r]
        if not isinstance(s, str) or lengths.get(s, 0.0) <= 0:
            continue
        off = track.offset(s, k, lengths[s])
        if off is None:
            continue
        if r == r0 and k == k0:
            lo = max(0.0, off - back_m)
        if r == r1 and k == k1:
            hi = off
    for r in {r0, r1}:
        s = ids[r]
        if isinstance(s, str) and lengths.get(s, 0.0) > 0:
            a = lo if (r == r0 and lo is not None) else 0.0
            b = hi if (r == r1 and hi is not None) else lengths[s]
            share[r] = float(np.clip((b - a) / lengths[s], 0.0, 1.0))
    return share


def observed_span(fixes: pd.DataFrame) -> tuple[float, float] | None:
    """First and last time (epoch s) of the fixes ingest keeps (none of the quarantined kinds)."""
    ok = fixes[~fixes["artefact"].isin(list(QUARANTINED_KINDS))]
    if ok.empty:
        return None
    return float(ok["t"].min()), float(ok["t"].max())


def _chains(successors: dict, lengths: dict, a: str, b: str, max_m: float) -> list[tuple[float, list[str]]]:
    """Every chain a -> x1..xk -> b (1 <= k <= MAX_SKIPPED, no repeats) with total x length <= max_m."""
    found: list[tuple[float, list[str]]] = []
    stack = [(0.0, [a])]
    while stack:
        used, path = stack.pop()
        for s in sorted(successors.get(path[-1], ())):
            tot = used + lengths.get(s, 0.0)
            if s in path or s == b or tot > max_m:
                continue
            if b in successors.get(s, ()):
                found.append((tot, path[1:] + [s]))
            if len(path) < MAX_SKIPPED:
                stack.append((tot, path + [s]))
    return found


#: Largest mean distance (m) between a segment and the car's positions for the car to have
#: driven it where SUMO puts the car on no segment.
FOLLOW_M = 3.0


def _stepless(like: dict, segment: str, t) -> dict:
    """A put-back segment: no step, no amounts, entered and left at ``t``."""
    return {**{k: np.nan for k in like}, "trip_id": like["trip_id"], "segment_id": segment,
            "t_enter": t, "t_exit": t, "n_steps": 0, "ev_steps": 0}


def _follow(successors: dict, a: str, track: _Track, path) -> list[str]:
    """Successors of ``a`` (up to :data:`MAX_SKIPPED` in a row) that lie along the car's ``path``."""
    out: list[str] = []
    cur = a
    while len(out) < MAX_SKIPPED:
        fits = [(track.fit(s, path), s) for s in sorted(successors.get(cur, ())) if s not in out and s != a]
        fits = [(f[0], s) for f, s in fits if f[0] <= FOLLOW_M and f[1] <= 2 * FOLLOW_M]
        if not fits:
            break
        cur = min(fits)[1]
        out.append(cur)
    return out


def _insert_skipped(runs: pd.DataFrame, successors: dict, lengths: dict, track: _Track | None) -> pd.DataFrame:
    rows = runs.to_dict("records")
    out: list[dict] = []
    last = None  # (row number, segment) of the last observed segment; runs without one are skipped over
    for i, r in enumerate(rows):
        b = r["segment_id"]
        if not isinstance(b, str):
            out.append(r)
            continue
        if last is not None and b not in successors.get(last[1], ()):
            j, a, at = last
            # the chain lies along what the car drove while it was booked to a, the gap and b
            budget = float(np.nansum([rows[k]["dist_m"] for k in range(j, i + 1)])) + CHAIN_SLACK_M
            cands = _chains(successors, lengths, a, b, budget)
            if cands:
                if track is not None:
                    path = track.path(j, i)
                    cands.sort(key=lambda c: (round(track.cost(a, c[1], b, path), 1), c[0], c[1]))
                else:
                    cands.sort(key=lambda c: (c[0], c[1]))
                out.extend(_stepless(r, s, r["t_enter"]) for s in cands[0][1])
            elif track is not None and i > j + 1:
                # the car left the segment network (a SUMO road the network does not have): put
                # back the segments it still drove on before it left
                follow = _follow(successors, a, track, track.path(j + 1, i - 1))
                out[at + 1: at + 1] = [_stepless(rows[j], s, rows[j]["t_exit"]) for s in follow]
        out.append(r)
        last = (i, b, len(out) - 1)
    df = pd.DataFrame(out, columns=runs.columns)
    df["n_steps"] = df["n_steps"].astype("int64")
    df["ev_steps"] = df["ev_steps"].astype("int64")
    return df


def route_segments(edges, index) -> list[str]:
    """Segments along a route of SUMO edges, in order, without repeats in a row."""
    out: list[str] = []
    for e in edges:
        for s, _, _ in index.on_edge(e):
            if not out or out[-1] != s:
                out.append(s)
    return out


def write_parquet(df: pd.DataFrame, path) -> None:
    """Parquet without pandas' index (deterministic bytes for equal content)."""
    df.to_parquet(path, index=False, compression="zstd")


def compare_quarantine(out_dir, quarantined) -> dict:
    """Check ingest's quarantine against the injected GPS artefacts of a simulated history.

    Parameters
    ----------
    out_dir : path
        The simulator's output folder (reads ``truth/gps_artefacts.parquet``).
    quarantined : iterable of (source_path, row_number, reason)
        Rows of the ``quarantine`` table for the GPS files.

    Returns
    -------
    dict
        ``expected`` and ``quarantined`` counts, ``exact`` (same file/row set), ``reasons_ok``
        (each reason starts with the expected prefix), ``unexpected`` and ``missed`` rows.
    """
    art = pd.read_parquet(Path(out_dir) / "truth" / "gps_artefacts.parquet")
    want = art[art["expect_quarantine"]]
    exp = {(Path(f).name, int(r)): p for f, r, p in want[["gps_file", "row_number", "reason_prefix"]].itertuples(index=False)}
    got = {(Path(p).name, int(r)): reason for p, r, reason in quarantined}
    return {"expected": len(exp), "quarantined": len(got), "exact": got.keys() == exp.keys(),
            "reasons_ok": all(str(got.get(k, "")).startswith(p) for k, p in exp.items()),
            "unexpected": sorted(set(got) - set(exp)), "missed": sorted(set(exp) - set(got))}

