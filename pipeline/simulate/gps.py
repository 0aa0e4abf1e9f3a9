"""GPS receiver model: fixes every ``sampling_s`` with Gaussian error and real receivers' artefacts.

Error: each axis (east, north) is a first-order Gauss-Markov process with standard deviation
``sigma_m`` and correlation time ``tau_s`` (consecutive fixes of a real receiver are not
independent); ``tau_s = 0`` gives white noise. Artefacts, all recorded in the truth:

* ``no_fix`` - a cold start: the first fixes of some trips are ``0, 0`` (the receiver's "no
  position"); ingest must quarantine them.
* ``outlier`` - a multipath jump of several hundred metres on a single fix, placed only where
  the previous fix is present one interval earlier, so it is physically impossible for a car;
  ingest must quarantine it as an impossible jump.
* ``duplicate`` - the receiver sends the same fix twice (same time); ingest must quarantine
  the copy.
* ``dropout`` - no fixes for 5-30 s (tunnel, urban canyon): rows are missing, nothing to
  quarantine.
* ``frozen`` - at standstill the receiver pins the position: the fix repeats exactly while the
  car stands; plausible, kept by ingest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

_M_PER_DEG = 111_320.0
#: Artefacts that a correct ingest quarantines (and the start of the reason it gives).
QUARANTINED_KINDS = {
    "no_fix": "latitude and longitude both 0",
    "outlier": "impossible jump",
    "duplicate": "duplicate fix",
}


@dataclass
class GpsModel:
    """Receiver parameters (rates are per fix)."""

    sampling_s: float = 1.0
    sigma_m: float = 5.0
    tau_s: float = 5.0
    speed_sigma_ms: float = 0.3
    no_fix_trip_share: float = 0.15
    outlier_rate: float = 1 / 400
    outlier_min_m: float = 400.0
    duplicate_rate: float = 1 / 1500
    dropout_rate: float = 1 / 600
    dropout_s: tuple[float, float] = (5.0, 30.0)
    freeze_after_s: float = 3.0


def sample_trip(steps: pd.DataFrame, model: GpsModel, rng: np.random.Generator) -> tuple[pd.DataFrame, list[dict]]:
    """GPS fixes of one driven trip.

    Parameters
    ----------
    steps : pandas.DataFrame
        The trip's SUMO steps (``t, lon, lat, speed_ms``), in time order.
    model : GpsModel
    rng : numpy.random.Generator

    Returns
    -------
    fixes : pandas.DataFrame
        ``t, lat, lon, speed_kmh, artefact`` (artefact '' for a normal fix), file order.
    dropouts : list of dict
        ``{"kind": "dropout", "t_from", "t_to", "n_missing"}``.
    """
    if steps.empty:
        return pd.DataFrame(columns=["t", "lat", "lon", "speed_kmh", "artefact"]), []
    st = steps["t"].to_numpy()
    dt = model.sampling_s
    # Fix times on the trip's own grid: the first step time, then every dt.
    t = st[0] + dt * np.arange(int(np.floor((st[-1] - st[0]) / dt + 1e-9)) + 1)
    lat = np.interp(t, st, steps["lat"].to_numpy())
    lon = np.interp(t, st, steps["lon"].to_numpy())
    v = np.interp(t, st, steps["speed_ms"].to_numpy())
    n = len(t)

    # Gauss-Markov position error.
    rho = float(np.exp(-dt / model.tau_s)) if model.tau_s > 0 else 0.0
    w = rng.standard_normal((n, 2)) * model.sigma_m
    e = np.empty((n, 2))
    e[0] = w[0]
    q = np.sqrt(1.0 - rho * rho)
    for i in range(1, n):
        e[i] = rho * e[i - 1] + q * w[i]
    coslat = np.cos(np.radians(lat))
    glat = lat + e[:, 1] / _M_PER_DEG
    glon = lon + e[:, 0] / (_M_PER_DEG * coslat)
    gv = np.maximum(0.0, v + rng.standard_normal(n) * model.speed_sigma_ms)
    gv[v < 0.05] = 0.0
    kind = np.full(n, "", dtype=object)

    # Frozen fix at standstill: position pinned after freeze_after_s standing.
    stand = v < 0.05
    run_start = None
    for i in range(n):
        if stand[i]:
            if run_start is None:
                run_start = i
            elif t[i] - t[run_start] >= model.freeze_after_s:
                glat[i], glon[i] = glat[run_start], glon[run_start]
                kind[i] = "frozen"
        else:
            run_start = None

    keep = np.ones(n, dtype=bool)
    dropouts: list[dict] = []
    i = 5
    while i < n - 5:
        if rng.random() < model.dropout_rate:
            length = rng.uniform(*model.dropout_s)
            j = min(n - 2, i + max(1, int(round(length / dt))))
            keep[i:j] = False
            dropouts.append({"kind": "dropout", "t_from": float(t[i]), "t_to": float(t[j - 1]), "n_missing": int(j - i)})
            i = j + 3
        i += 1

    # Outliers: only where the previous fix exists one interval earlier (and is a normal one).
    jump_m = max(model.outlier_min_m, 3.0 * 70.0 * dt + 100.0)
    for i in range(5, n - 1):
        if keep[i] and keep[i - 1] and keep[i + 1] and kind[i - 1] == "" and kind[i] == "" \
                and rng.random() < model.outlier_rate:
            d = jump_m * (1.0 + 2.0 * rng.random())
            a = rng.uniform(0, 2 * np.pi)
            glat[i] = lat[i] + d * np.cos(a) / _M_PER_DEG
            glon[i] = lon[i] + d * np.sin(a) / (_M_PER_DEG * coslat[i])
            kind[i] = "outlier"

    if rng.random() < model.no_fix_trip_share:
        k = int(rng.integers(1, 4))
        glat[:k] = 0.0
        glon[:k] = 0.0
        gv[:k] = 0.0
        kind[:k] = "no_fix"

    fixes = pd.DataFrame({"t": t, "lat": glat, "lon": glon, "speed_kmh": gv * 3.6, "artefact": kind})[keep]
    # Duplicates: the same record twice in a row.
    dup = np.flatnonzero((fixes["artefact"].to_numpy() == "") & (rng.random(len(fixes)) < model.duplicate_rate))
    if len(dup):
        copies = fixes.iloc[dup].copy()
        copies["artefact"] = "duplicate"
        fixes = pd.concat([fixes, copies])
        order = np.argsort(np.concatenate([np.arange(len(fixes) - len(copies)), dup + 0.5]), kind="stable")
        fixes = fixes.iloc[order]
    return fixes.reset_index(drop=True), dropouts


def format_time(t_unix: np.ndarray) -> list[str]:
    """ISO-8601 UTC with milliseconds (``2026-01-05T07:31:02.000Z``)."""
    ms = np.round(np.asarray(t_unix) * 1000.0).astype("int64")
    return [s + "Z" for s in np.datetime_as_string(ms.astype("datetime64[ms]"), unit="ms")]


def write_csv(path, vehicle_id: str, fixes: pd.DataFrame) -> list[int]:
    """Write ``vehicle_id,t,lat,lon,speed_kmh`` rows; returns each fix's file line number.

    Line 1 is the header, so the first fix is on line 2 (what ``kerb ingest gps`` reports as
    the quarantine row number).
    """
    times = format_time(fixes["t"].to_numpy())
    lines = ["vehicle_id,t,lat,lon,speed_kmh"]
    for ts, la, lo, sp in zip(times, fixes["lat"].to_numpy(), fixes["lon"].to_numpy(), fixes["speed_kmh"].to_numpy()):
        lines.append(f"{vehicle_id},{ts},{la:.7f},{lo:.7f},{sp:.2f}")
    with open(path, "w", newline="\n") as f:
        f.write("\n".join(lines) + "\n")
    return list(range(2, len(fixes) + 2))
