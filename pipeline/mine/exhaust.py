"""What driving electric avoids: each segment's petrol-mode exhaust, from its petrol traversals.

For every matched traversal driven on petrol throughout (no 1 Hz signal sample in
``t_enter .. t_exit`` draws more than ``PETROL_MAX_KW`` from the HV battery — coasting with the
fuel cut and stops with the engine off are still petrol driving, electric propulsion and
electric idling are not — and the engine ran in at least one; the window covered without gaps,
at least ``min_fraction`` of the segment):

* **fuel** (ml) — ∫ ``fuel_rate_lph`` dt from the CAN signals where the car reports it;
  where it does not (a NULL in the window), from the emission model below (``fuel_source``);
* **NOx** (mg) — no car reports NOx on its bus, so it comes from the emission model the
  simulator drives with: SUMO's HBEFA4 plug-in hybrid petrol class
  (:data:`pipeline.sumo.phev.PHEV_ICE_CLASS`) evaluated on the traversal's own speed trace
  (CAN speed, acceleration from its differences) by SUMO's ``emissionsDrivingCycle``; one
  call per vehicle for all its petrol samples.

Per segment: n petrol traversals, mean fuel and NOx per traversal (``source = 'observed'``).
A segment the vehicle drove but never on petrol gets the median NOx (and fuel) per metre of
the observed ones times its length (``source = 'model'``, ``n = 0``). The planner's weight
w_s = d_s × NOx_s (instead of d_s × ē_s) reads :func:`exhaust_of`.
"""

from __future__ import annotations

import os
import subprocess
import tempfile
from pathlib import Path

import duckdb
import numpy as np
import pandas as pd

from pipeline.db import insert_frame, table_exists
from pipeline.errors import KerbError
from pipeline.mine.energy import DEFAULT_MIN_FRACTION, MAX_GAP_S
from pipeline.sumo.phev import PHEV_ICE_CLASS
from pipeline.sumo.sim import sumo_binary, sumo_home

#: Output columns of ``emissionsDrivingCycle`` (its fixed order, rates in mg/s).
_CYCLE_COLS = ("time", "speed", "accel", "slope", "co", "co2", "hc", "pmx", "nox", "fuel", "electricity")
#: HV battery draw (kW) above which a sample is electric driving (or electric idling).
PETROL_MAX_KW = 0.5
#: Petrol density (g/l) for the model's fuel mass -> volume.
PETROL_G_PER_L = 745.0

COLUMNS = ["vehicle_id", "segment_id", "n", "fuel_ml", "nox_mg", "nox_mg_max", "fuel_source", "nox_source", "source"]


def emission_rates(speed_ms: np.ndarray, accel_ms2: np.ndarray, emission_class: str | None = None) -> pd.DataFrame:
    """NOx and fuel (mg/s) of the HBEFA4 PHEV petrol class at each (speed, acceleration) sample,
    computed by SUMO's ``emissionsDrivingCycle``."""
    n = len(speed_ms)
    if n == 0:
        return pd.DataFrame({"nox": np.zeros(0), "fuel": np.zeros(0)})
    with tempfile.TemporaryDirectory(prefix="kerb_exhaust_") as tmp:
        cyc, out = Path(tmp) / "cycle.csv", Path(tmp) / "out.csv"
        np.savetxt(cyc, np.column_stack([np.arange(n, dtype=float), speed_ms, accel_ms2]), fmt="%.6f", delimiter=";")
        cp = subprocess.run([str(sumo_binary("emissionsDrivingCycle")), "-t", str(cyc), "-e",
                             emission_class or PHEV_ICE_CLASS, "-o", str(out)], capture_output=True, text=True,
                            env=dict(os.environ, SUMO_HOME=str(sumo_home())))
        if cp.returncode != 0 or not out.exists():
            raise KerbError(f"emissionsDrivingCycle failed: {(cp.stderr or cp.stdout).strip().splitlines()[-1:]}")
        res = pd.read_csv(out, sep=";", header=None, names=list(_CYCLE_COLS))
    if len(res) != n:
        raise KerbError(f"emissionsDrivingCycle returned {len(res)} rows for {n} samples")
    return res[["nox", "fuel"]].astype(float)


def _signals(con: duckdb.DuckDBPyConnection, vehicle: str) -> pd.DataFrame:
    return con.execute(
        """SELECT epoch_us(t) / 1e6 AS t, speed_kmh, fuel_rate_lph,
                  coalesce(hv_power_kw, hv_voltage_v * hv_current_a / 1000.0) AS p_kw,
                  coalesce(engine_running, NOT ev_mode) AS engine
           FROM can_signals WHERE vehicle_id = ? ORDER BY t""", [vehicle]).df()


def traversal_exhaust(con: duckdb.DuckDBPyConnection, vehicle: str,
                      min_fraction: float = DEFAULT_MIN_FRACTION) -> pd.DataFrame:
    """Fuel and NOx of every matched traversal of ``vehicle`` driven on petrol.

    Returns
    -------
    pandas.DataFrame
        trip_id, seq, segment_id, fraction, petrol (covered, engine on throughout, at least
        ``min_fraction`` of the segment), fuel_ml, fuel_source (``can`` | ``model``), nox_mg.
    """
    ms = con.execute(
        """SELECT trip_id, seq, segment_id, coalesce(fraction, 1.0) AS fraction,
                  epoch_us(t_enter) / 1e6 AS a, epoch_us(t_exit) / 1e6 AS b
           FROM matched_segments WHERE vehicle_id = ? AND t_enter IS NOT NULL AND t_exit IS NOT NULL
           ORDER BY trip_id, seq""", [vehicle]).df()
    cols = ["trip_id", "seq", "segment_id", "fraction", "petrol", "fuel_ml", "fuel_source", "nox_mg"]
    sig = _signals(con, vehicle)
    if ms.empty or len(sig) < 2:
        return pd.DataFrame(columns=cols)
    t = sig["t"].to_numpy(float)
    v = np.nan_to_num(sig["speed_kmh"].to_numpy(float)) / 3.6
    dt = np.diff(t, prepend=t[0])
    cont = np.concatenate([[False], np.diff(t) <= MAX_GAP_S])
    acc = np.where(cont, np.diff(v, prepend=v[0]) / np.where(dt > 0, dt, 1.0), 0.0)
    # an unknown battery draw counts as electric (it disqualifies the traversal)
    ev = ~(sig["p_kw"].to_numpy(float) <= PETROL_MAX_KW)
    petrol = sig["engine"].astype("boolean").fillna(False).to_numpy(bool)
    rates = pd.DataFrame({"nox": np.zeros(len(t)), "fuel": np.zeros(len(t))})
    if petrol.any():
        r = emission_rates(v[petrol], acc[petrol])
        rates.loc[petrol, "nox"] = r["nox"].to_numpy()
        rates.loc[petrol, "fuel"] = r["fuel"].to_numpy()
    # A sample holds its second (the 1 Hz grid): per sample, the mass emitted over it.
    step = np.where(cont, dt, 1.0)
    cum = lambda y: np.concatenate([[0.0], np.cumsum(y)])  # noqa: E731
    nox_c = cum(rates["nox"].to_numpy() * step)
    fuel_model_c = cum(rates["fuel"].to_numpy() * step / PETROL_G_PER_L)  # mg -> ml
    lph = sig["fuel_rate_lph"].to_numpy(float)
    fuel_can_c = cum(np.nan_to_num(lph) / 3.6 * step)  # l/h -> ml/s
    no_rate = cum(np.isnan(lph).astype(float))
    bad = cum((~cont).astype(float))
    n_ev, n_engine = cum(ev.astype(float)), cum(petrol.astype(float))
    a, b = ms["a"].to_numpy(float), ms["b"].to_numpy(float)
    # Samples lo .. hi-1 lie in (a, b]: each sample reports the second before it.
    lo = np.searchsorted(t, a, "right")
    hi = np.searchsorted(t, b, "right")
    inside = (a >= t[0]) & (b <= t[-1]) & (hi > lo)
    covered = inside & (bad[hi] - bad[lo] == 0)
    is_petrol = (covered & (n_ev[hi] - n_ev[lo] == 0) & (n_engine[hi] - n_engine[lo] > 0)
                 & (ms["fraction"].to_numpy(float) >= min_fraction))
    can_ok = (no_rate[hi] - no_rate[lo]) == 0
    out = ms[["trip_id", "seq", "segment_id", "fraction"]].copy()
    out["petrol"] = is_petrol
    out["fuel_ml"] = np.where(is_petrol, np.where(can_ok, fuel_can_c[hi] - fuel_can_c[lo],
                                                  fuel_model_c[hi] - fuel_model_c[lo]), np.nan)
    out["fuel_source"] = np.where(is_petrol, np.where(can_ok, "can", "model"), None)
    out["nox_mg"] = np.where(is_petrol, nox_c[hi] - nox_c[lo], np.nan)
    return out[cols]


def exhaust_stats(con: duckdb.DuckDBPyConnection, vehicle: str, trav: pd.DataFrame) -> pd.DataFrame:
    """Per segment: observed petrol statistics, and length-scaled estimates for the segments
    the vehicle drove but never on petrol (rows as in ``segment_exhaust``)."""
    pt = trav[trav["petrol"]]
    obs = pd.DataFrame(columns=COLUMNS)
    if len(pt):
        g = pt.groupby("segment_id")
        obs = pd.DataFrame({"n": g.size(), "fuel_ml": g["fuel_ml"].mean(), "nox_mg": g["nox_mg"].mean(),
                            "nox_mg_max": g["nox_mg"].max(),
                            "fuel_source": g["fuel_source"].agg(lambda s: "can" if (s == "can").all() else "model")
                            }).reset_index()
        obs["nox_source"], obs["source"] = "model:hbefa4", "observed"
    driven = sorted(set(trav["segment_id"]) - set(obs["segment_id"]))
    mod = pd.DataFrame(columns=COLUMNS)
    if driven and len(obs):
        length = dict(con.execute("SELECT segment_id, length_m FROM segments").fetchall())
        lo = np.array([max(length.get(s, np.nan), 1.0) for s in obs["segment_id"]])
        per_m_nox = float(np.nanmedian(obs["nox_mg"].to_numpy(float) / lo))
        per_m_fuel = float(np.nanmedian(obs["fuel_ml"].to_numpy(float) / lo))
        ld = np.array([length.get(s, np.nan) for s in driven])
        mod = pd.DataFrame({"segment_id": driven, "n": 0, "fuel_ml": per_m_fuel * ld, "nox_mg": per_m_nox * ld,
                            "nox_mg_max": np.nan, "fuel_source": "model", "nox_source": "model:hbefa4",
                            "source": "model"})
        mod = mod[np.isfinite(ld)]
    df = pd.concat([f for f in (obs, mod) if len(f)], ignore_index=True) if len(obs) or len(mod) else obs
    return df.assign(vehicle_id=vehicle)[COLUMNS] if len(df) else pd.DataFrame(columns=COLUMNS)


def segment_exhaust(con: duckdb.DuckDBPyConnection, vehicle: str, min_fraction: float = DEFAULT_MIN_FRACTION) -> dict:
    """Recompute ``vehicle``'s rows of ``segment_exhaust`` (call inside a stage run)."""
    trav = traversal_exhaust(con, vehicle, min_fraction)
    df = exhaust_stats(con, vehicle, trav)
    con.execute("DELETE FROM segment_exhaust WHERE vehicle_id = ?", [vehicle])
    if len(df):
        df = df.astype({"n": "int64"})
        insert_frame(con, "segment_exhaust", df)
    pt = trav[trav["petrol"]] if len(trav) else trav
    return {"petrol_traversals": int(len(pt)),
            "fuel_from_can": int((pt["fuel_source"] == "can").sum()) if len(pt) else 0,
            "segments_observed": int((df["source"] == "observed").sum()) if len(df) else 0,
            "segments_model": int((df["source"] == "model").sum()) if len(df) else 0}


def exhaust_of(con: duckdb.DuckDBPyConnection, vehicle: str) -> dict[str, float]:
    """NOx (mg) per petrol traversal of every segment with a row, for the planner's weight."""
    if not table_exists(con, "segment_exhaust"):
        return {}
    return {s: float(v) for s, v in con.execute(
        "SELECT segment_id, nox_mg FROM segment_exhaust WHERE vehicle_id = ? AND nox_mg IS NOT NULL",
        [vehicle]).fetchall()}


def exhaust_from_trips(con: duckdb.DuckDBPyConnection, vehicle: str, trip_ids) -> dict[str, float]:
    """NOx (mg) per petrol traversal from the petrol traversals of ``trip_ids`` only (validation's
    training trips: a held-out trip never informs its own weight); {} without decoded signals."""
    trav = traversal_exhaust(con, vehicle)
    if trav.empty:
        return {}
    df = exhaust_stats(con, vehicle, trav[trav["trip_id"].isin(set(trip_ids))])
    return {s: float(v) for s, v in zip(df["segment_id"], df["nox_mg"]) if np.isfinite(v)}
