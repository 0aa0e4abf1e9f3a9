"""Scoring a match against ground truth, by length.

* precision = |matched ∩ true| / |matched|
* recall    = |matched ∩ true| / |true|
* RMF (Newson & Krumm's route mismatch fraction) = (d- + d+) / d0, with d- the true length
  missed, d+ the length matched but not true and d0 the true length.

Lengths are segment lengths; a matched segment counts with its reported ``fraction`` (the first
and last segments of a piece are partly driven), a true segment with its full length unless a
truth fraction is given. The simulator's truth gives two (:mod:`pipeline.simulate.truth`): the
share driven between the first and the last GPS fix (``observed_fraction``, what any matcher can
know of; the headline scores) and the share driven at all (``fraction``; ``whole_drive``). Repeated segments (loops) count once: a driven loop is still the
same road.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.errors import InputFileError


def _weights(ids: Iterable[str], lengths: Mapping[str, float], fractions=None) -> dict[str, float]:
    out: dict[str, float] = {}
    fr = fractions if fractions is not None else [1.0] * len(list(ids))
    for s, f in zip(ids, fr):
        w = float(lengths.get(s, 0.0)) * float(min(max(f, 0.0), 1.0))
        out[s] = max(out.get(s, 0.0), w)
    return out


def score_trip(matched: list[str], truth: list[str], lengths: Mapping[str, float],
               matched_fraction: list[float] | None = None,
               truth_fraction: list[float] | None = None,
               truth_driven_m: list[float] | None = None) -> dict:
    """Precision, recall and RMF of one trip.

    Parameters
    ----------
    matched, truth : list of str
        Segment ids (matched in any order; pieces concatenated).
    lengths : mapping
        segment_id -> length in metres.
    matched_fraction, truth_fraction : list of float, optional
        Covered fraction of each listed segment.
    truth_driven_m : list of float, optional
        Metres the truth says were driven on each true segment (the simulator's ``dist_m``).
        Gives ``recall_driven``: the share of the driven distance on matched segments, which
        does not count the few metres a simulator attributes to a segment it only clips at a
        junction as a whole missed segment.

    Returns
    -------
    dict
        ``precision, recall, rmf, matched_m, true_m, common_m`` (+ ``recall_driven,
        driven_m, driven_common_m`` with ``truth_driven_m``).
    """
    wm = _weights(matched, lengths, matched_fraction)
    wt = _weights(truth, lengths, truth_fraction)
    common = sum(min(w, wt[s]) for s, w in wm.items() if s in wt)
    m_len, t_len = sum(wm.values()), sum(wt.values())
    precision = common / m_len if m_len > 0 else (1.0 if t_len == 0 else 0.0)
    recall = common / t_len if t_len > 0 else 1.0
    rmf = ((t_len - common) + (m_len - common)) / t_len if t_len > 0 else 0.0
    out = {"precision": precision, "recall": recall, "rmf": rmf,
           "matched_m": m_len, "true_m": t_len, "common_m": common}
    if truth_driven_m is not None:
        d = np.nan_to_num(np.asarray(truth_driven_m, dtype=float), nan=0.0)
        hit = np.array([s in wm for s in truth], dtype=bool)
        out["driven_m"] = float(d.sum())
        out["driven_common_m"] = float(d[hit].sum())
        out["recall_driven"] = out["driven_common_m"] / out["driven_m"] if out["driven_m"] > 0 else 1.0
    return out


def evaluate_frames(matched: pd.DataFrame, truth: pd.DataFrame, lengths: Mapping[str, float],
                    fraction_col: str = "fraction") -> dict:
    """Score every trip present in ``truth``.

    Parameters
    ----------
    matched : pandas.DataFrame
        ``matched_segments`` rows (``vehicle_id, trip_id, segment_id, fraction``).
    truth : pandas.DataFrame
        ``vehicle_id, trip_id, seq, segment_id`` (optionally ``fraction``).
    lengths : mapping
        segment_id -> length (m).
    fraction_col : str
        The truth column holding each true segment's driven share (all 1 when absent).

    Returns
    -------
    dict
        ``trips`` (per-trip scores) and the medians / length-weighted totals.
    """
    per = []
    mg = {k: g for k, g in matched.groupby(["vehicle_id", "trip_id"], sort=False)}
    for key, g in truth.sort_values(["vehicle_id", "trip_id", "seq"]).groupby(["vehicle_id", "trip_id"]):
        mrows = mg.get(key)
        m_ids = [] if mrows is None else mrows["segment_id"].tolist()
        m_fr = None if mrows is None else mrows["fraction"].fillna(1.0).tolist()
        t_fr = g[fraction_col].fillna(1.0).tolist() if fraction_col in g else None
        t_dr = g["dist_m"].tolist() if "dist_m" in g else None
        s = score_trip(m_ids, g["segment_id"].tolist(), lengths, m_fr, t_fr, t_dr)
        per.append({"vehicle_id": key[0], "trip_id": key[1], **s})
    return summarize(per)


def summarize(per: list[dict]) -> dict:
    """Medians and length-weighted totals of per-trip scores."""
    if not per:
        return {"trips": [], "n_trips": 0}
    df = pd.DataFrame(per)
    common, m_len, t_len = df["common_m"].sum(), df["matched_m"].sum(), df["true_m"].sum()
    extra = {}
    if "driven_m" in df and df["driven_m"].sum() > 0:
        extra["recall_driven"] = float(df["driven_common_m"].sum() / df["driven_m"].sum())
    return {
        "n_trips": len(df),
        "precision": float(common / m_len) if m_len else 0.0,
        "recall": float(common / t_len) if t_len else 0.0,
        "rmf": float(((t_len - common) + (m_len - common)) / t_len) if t_len else 0.0,
        "median_precision": float(np.median(df["precision"])),
        "median_recall": float(np.median(df["recall"])),
        "median_rmf": float(np.median(df["rmf"])),
        **extra,
        "trips": per,
    }


def _truth_frame(path) -> pd.DataFrame:
    p = Path(path)
    if p.is_dir():
        cand = [p / "segments.parquet", p / "truth" / "segments.parquet"]
        p = next((c for c in cand if c.exists()), cand[0])
    if not p.exists():
        raise InputFileError(p, "truth file not found")
    try:
        df = pd.read_parquet(p)
    except Exception as e:  # pyarrow raises several types for a non-Parquet file
        raise InputFileError(p, f"not a readable Parquet file ({type(e).__name__})") from None
    missing = {"trip_id", "seq", "segment_id"} - set(df.columns)
    if missing:
        raise InputFileError(p, f"missing column(s) {', '.join(sorted(missing))}")
    return df


def evaluate_db(con, truth_path, vehicle: str | None = None) -> dict:
    """Score the database's ``matched_segments`` against a ground-truth Parquet.

    Truth trips are paired with database trips by ``(vehicle_id, trip_id)`` when both exist,
    else by the largest time overlap (the simulator names its trips, ingest names them again).

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    truth_path : path
        Parquet with ``trip_id, seq, segment_id`` (and ``t_enter, t_exit`` for pairing by time;
        optionally ``vehicle_id``, ``fraction``, ``observed_fraction``, ``dist_m``), or a folder
        holding ``segments.parquet``.
    vehicle : str, optional
        The vehicle the truth belongs to when it has no ``vehicle_id`` column.

    Returns
    -------
    dict
        As :func:`evaluate_frames`, scored with ``observed_fraction`` when the truth has it (then
        with ``whole_drive``: the same scores with ``fraction``).
    """
    truth = _truth_frame(truth_path)
    if "vehicle_id" not in truth:
        truth = truth.assign(vehicle_id=vehicle)
    trips = con.execute("SELECT vehicle_id, trip_id, epoch(t_start) AS a, epoch(t_end) AS b FROM trips").df()
    keys = set(zip(trips["vehicle_id"], trips["trip_id"]))
    pair: dict = {}
    for (v, tid), g in truth.groupby(["vehicle_id", "trip_id"], dropna=False):
        if (v, tid) in keys:
            pair[(v, tid)] = (v, tid)
            continue
        if "t_enter" not in g or "t_exit" not in g:
            continue
        a = pd.to_datetime(g["t_enter"], utc=True).min().timestamp()
        b = pd.to_datetime(g["t_exit"], utc=True).max().timestamp()
        cand = trips if v is None or pd.isna(v) else trips[trips["vehicle_id"] == v]
        ov = (np.minimum(cand["b"], b) - np.maximum(cand["a"], a)).to_numpy()
        if len(ov) and ov.max() > 0:
            j = int(np.argmax(ov))
            pair[(v, tid)] = (cand["vehicle_id"].iloc[j], cand["trip_id"].iloc[j])
    truth = truth[[k in pair for k in zip(truth["vehicle_id"], truth["trip_id"])]].copy()
    mapped = [pair[k] for k in zip(truth["vehicle_id"], truth["trip_id"])]
    truth["vehicle_id"] = [m[0] for m in mapped]
    truth["trip_id"] = [m[1] for m in mapped]
    matched = con.execute("SELECT vehicle_id, trip_id, segment_id, fraction FROM matched_segments").df()
    lengths = dict(con.execute("SELECT segment_id, length_m FROM segments").fetchall())
    keep = ["vehicle_id", "trip_id", "seq", "segment_id"] + [
        c for c in ("fraction", "observed_fraction", "dist_m") if c in truth]
    if "observed_fraction" not in truth:
        return evaluate_frames(matched, truth[keep], lengths)
    # The simulator's truth knows what the GPS saw: score against that, and report the whole
    # drive too (it also counts what the car drove before the first and after the last fix).
    out = evaluate_frames(matched, truth[keep], lengths, fraction_col="observed_fraction")
    full = evaluate_frames(matched, truth[keep], lengths, fraction_col="fraction")
    out["truth"] = "observed_fraction"
    out["whole_drive"] = {k: full[k] for k in ("precision", "recall", "rmf", "median_precision", "median_recall")}
    return out
