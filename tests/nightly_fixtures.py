"""Inputs of the nightly tests: a valid ``kerb.toml`` (:data:`GOOD`) with the files it names, and
a day of synthetic VED trips for an inbox and the ``kerb.toml`` of a batch over such inboxes.
Plain functions: each call writes into its own folder.
"""

from __future__ import annotations

import json
from pathlib import Path

import duckdb

from pipeline.nightly.state import table_checksums


def write_config(tmp_path: Path, body: str) -> Path:
    """``body`` as ``tmp_path/kerb.toml``, beside the small files :data:`GOOD` names."""
    (tmp_path / "city.osm").write_text("<osm/>")
    (tmp_path / "inbox" / "car1").mkdir(parents=True, exist_ok=True)
    (tmp_path / "car.dbc").write_text("VERSION \"\"")
    p = tmp_path / "kerb.toml"
    p.write_text(body)
    return p


GOOD = """
[network]
osm = "city.osm"
[[vehicles]]
id = "car1"
inbox = "inbox/car1"
gps = ["*.csv"]
can = ["*.log"]
dbc = "car.dbc"
[[density]]
path = "peds/*.xml"
[plan]
problems = ["expected", "robust"]
budget_kwh = 2
[validate]
trips = 0
[export]
folder = "out"
"""


def write_ved_day(con, folder, seeds, day: int, vehicle: str = "car1") -> Path:
    """One day of ``vehicle``'s trips (one synthetic trace per seed on ``con``'s network) as a VED
    CSV in ``folder``; returns its path."""
    from pipeline.match.compact import MatchNetwork
    from pipeline.match.synthetic import make_trace

    net = MatchNetwork.from_db(con)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"day{day:02d}.csv"
    # VED layout: GPS and HV-battery signals in one file, so mining has energy to plan with.
    lines = ["DayNum,VehId,Trip,Timestamp(ms),Latitude[deg],Longitude[deg],Vehicle Speed[km/h],"
             "Engine RPM[RPM],HV Battery Current[A],HV Battery SOC[%],HV Battery Voltage[V]"]
    for k, seed in enumerate(seeds):
        tr = make_trace(net, seed, length_m=1500.0)
        start = 100 + day + k / 24
        for i, (la, lo) in enumerate(zip(tr.lat, tr.lon)):
            lines.append(f"{start:.6f},{vehicle},{day}_{k},{i * 1000},{la:.7f},{lo:.7f},{30 + i % 20},"
                         f"0,{20 + (i * 7) % 30:.1f},{60 - i * 0.01:.2f},300.0")
    path.write_text("\n".join(lines) + "\n")
    return path


def batch_config(root: Path, osm, vehicles, problems) -> Path:
    """``root/kerb.toml`` of a nightly batch on ``osm``: each vehicle's GPS from ``inbox/<id>``
    (``*.csv``), the ``problems`` planned, no validation, exports in ``root/exports``."""
    cars = "".join(f'[[vehicles]]\nid = "{v}"\ninbox = "inbox/{v}"\ngps = ["*.csv"]\n' for v in vehicles)
    cfg = root / "kerb.toml"
    cfg.write_text(f'[network]\nosm = "{osm}"\n{cars}[plan]\nproblems = {json.dumps(list(problems))}\n'
                   '[validate]\ntrips = 0\n[export]\nfolder = "exports"\n')
    return cfg


def db_checksums(db) -> dict:
    """Every table's checksum of the database ``db`` (opened read-only)."""
    con = duckdb.connect(str(db), read_only=True)
    try:
        return table_checksums(con)
    finally:
        con.close()
