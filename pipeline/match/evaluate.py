"""Scoring a match against ground truth, by length.

* precision = |matched ∩ true| / |matched|
* recall    = |matched ∩ true| / |true|
* RMF (Newson & Krumm's route mismatch fraction) = (d- + d+) / d0, with d- the true length
  missed, d+ the length matched but not true and d0 the true length.

Lengths are segment lengths; a matched segment counts with its reported ``fraction`` (the first
and last segments of a piece are partly driven), a true segment with its full length unless a
truth fraction is given. Repeated segments (loops) count once: a driven loop is still the
same road.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np
import pandas as pd


def _weights(ids: Iterable[str], lengths: Mapping[str, float], fractions=None) -> dict[str, float]:
    out: dict[str, float] = {}
    fr = fractions if fractions is not None else [1.0] * len(list(ids))
    for s, f in zip(ids, fr):
        w = float(lengths.get(s, 0.0)) * float(min(max(f, 0.0), 1.0))
        out[s] = max(out.get(s, 0.0), w)
    return out


def score_trip(matched: list[str], truth: list[str], lengths: Mapping[str, float],
               matched_fraction: list[float] | None = None,
               truth_fraction: list[float] | None = None) -> dict:
    """Precision, recall and RMF of one trip.

    Parameters
    ----------
    matched, truth : list of str
        Segment ids (matched in any order; pieces concatenated).
    lengths : mapping
        segment_id -> length in metres.
    matched_fraction, truth_fraction : list of float, optional
        Covered fraction of each listed segment.

    Returns
    -------
    dict
        ``precision, recall, rmf, matched_m, true_m, common_m``.
    """
    wm = _weights(matched, lengths, matched_fraction)
    wt = _weights(truth, lengths, truth_fraction)
    common = sum(min(w, wt[s]) for s, w in wm.items() if s in wt)
    m_len, t_len = sum(wm.values()), sum(wt.values())
    precision = common / m_len if m_len > 0 else (1.0 if t_len == 0 else 0.0)
    recall = common / t_len if t_len > 0 else 1.0
    rmf = ((t_len - common) + (m_len - common)) / t_len if t_len > 0 else 0.0
    return {"precision": precision, "recall": recall, "rmf": rmf,
            "matched_m": m_len, "true_m": t_len, "common_m": common}


def evaluate_frames(matched: pd.DataFrame, truth: pd.DataFrame, lengths: Mapping[str, float]) -> dict:
    """Score every trip present in ``truth``.

    Parameters
    ----------
    matched : pandas.DataFrame
        ``matched_segments`` rows (``vehicle_id, trip_id, segment_id, fraction``).
    truth : pandas.DataFrame
        ``vehicle_id, trip_id, seq, segment_id`` (optionally ``fraction``).
    lengths : mapping
        segment_id -> length (m).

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
        t_fr = g["fraction"].tolist() if "fraction" in g else None
        s = score_trip(m_ids, g["segment_id"].tolist(), lengths, m_fr, t_fr)
        per.append({"vehicle_id": key[0], "trip_id": key[1], **s})
    return summarize(per)


def summarize(per: list[dict]) -> dict:
    """Medians and length-weighted totals of per-trip scores."""
    if not per:
        return {"trips": [], "n_trips": 0}
    df = pd.DataFrame(per)
    common, m_len, t_len = df["common_m"].sum(), df["matched_m"].sum(), df["true_m"].sum()
    return {
        "n_trips": len(df),
        "precision": float(common / m_len) if m_len else 0.0,
        "recall": float(common / t_len) if t_len else 0.0,
        "rmf": float(((t_len - common) + (m_len - common)) / t_len) if t_len else 0.0,
        "median_precision": float(np.median(df["precision"])),
        "median_recall": float(np.median(df["recall"])),
        "median_rmf": float(np.median(df["rmf"])),
        "trips": per,
    }
