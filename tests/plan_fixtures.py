"""The planner's small tables as fixtures (a pytest plugin, registered in ``tests/conftest.py``).

``fill_tables(con)`` writes a small route store with energies, hourly densities (one hour missing)
and flows: a plain function (``bench/bench_hostile.py`` calls it too) and the session fixture of
the same name (so module-scoped fixtures can use it). ``planned_db``: a fresh database under
``tmp_path`` holding those tables.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest


def fill_tables(con, vehicle="v1", hours_missing=(3,)):
    """A small route store with energies, hourly densities (one hour missing) and flows."""
    rng = np.random.default_rng(5)
    routes = {"A": (["s1", "s2", "s3", "s4"], 5), "B": (["s1", "s2", "s5"], 3), "C": (["s6", "s2", "s5", "s7"], 2)}
    for rid, (segs, n) in routes.items():
        con.execute("INSERT INTO routes (vehicle_id, route_id, segments, count) VALUES (?, ?, ?, ?)",
                    [vehicle, rid, segs, n])
    segs = sorted({s for r, _ in routes.values() for s in r})
    mean = rng.uniform(0.005, 0.05, len(segs))
    energy = pd.DataFrame({"vehicle_id": vehicle, "segment_id": segs, "n": 5, "mean_kwh": mean,
                           "max_kwh": mean * 1.3, "source": "observed"})
    grid = [(s, h) for s in segs for h in range(24)]
    dens = pd.DataFrame([(s, h, float(rng.integers(0, 200)), "test") for s, h in grid
                         if h not in hours_missing or s != "s2"], columns=["segment_id", "hour", "persons", "source"])
    flow = pd.DataFrame([(s, h, float(rng.uniform(0.5, 2)), "test") for s, h in grid],
                        columns=["segment_id", "hour", "flow", "source"])
    for table, df in (("segment_energy", energy), ("pedestrian_density", dens), ("segment_flow", flow)):
        con.register("_df", df)
        con.execute(f"INSERT INTO {table} BY NAME SELECT * FROM _df")
        con.unregister("_df")
    return routes


@pytest.fixture(scope="session", name="fill_tables")
def fill_tables_fixture():
    """``fill_tables(con, vehicle="v1", hours_missing=(3,))``: the small planning tables on ``con``."""
    return fill_tables


@pytest.fixture
def planned_db(tmp_db):
    """A fresh database (``tmp_path``) holding :func:`fill_tables`' tables, not yet planned."""
    from pipeline.db import connect

    con = connect(tmp_db)
    fill_tables(con)
    con.close()
    return tmp_db
