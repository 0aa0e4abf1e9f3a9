"""The paper's instances, as ``kerb solve`` documents and value types (tests, bench, docs).

- :func:`y_network` — case study of Problem 3: r1, r2 -> r3, 0.025 kWh and 50 pedestrians on
  each, 20 vehicles from r1 and 20 from r2, flows 20/20/40.
- :func:`worked_example` — the three routes from r1 (100/200/400 times) of the Optimisation
  section; p = 1, 3/7, 1/7, 6/7, 4/7 on r1..r5. Energies and densities are not in the paper:
  made-up but fixed values.
- :func:`four_routes` — a UCD-campus-like store: four overlapping routes from r1 with
  probabilities 0.4/0.3/0.2/0.1, energies drawn in 0–0.05 kWh (the paper's range), Max-Forecast
  energies 1–1.6 × the mean.
"""

from __future__ import annotations

import numpy as np

from pipeline.constructs.route import Route


def y_network(problem: str = "expected", budget: float = 0.01, **extra) -> dict:
    """The Y network as an instance document (``extra``: green_zones, pollutant_caps)."""
    seg = {"energy_kwh": 0.025, "pedestrians": 50}
    return {
        "problem": problem,
        "segments": {"r1": dict(seg, flow=20), "r2": dict(seg, flow=20), "r3": dict(seg, flow=40)},
        "fleet": [
            {"id": "from_r1", "vehicles": 20, "budget_kwh": budget, "origin": "r1",
             "routes": [{"id": "A", "segments": ["r1", "r3"], "count": 1}]},
            {"id": "from_r2", "vehicles": 20, "budget_kwh": budget, "origin": "r2",
             "routes": [{"id": "B", "segments": ["r2", "r3"], "count": 1}]},
        ],
        **extra,
    }


def worked_example(problem: str = "expected", budget: float = 0.05) -> dict:
    """The worked example of the Optimisation section as an instance document."""
    return {
        "problem": problem, "budget_kwh": budget, "origin": "r1",
        "routes": [{"id": "R1", "segments": ["r1", "r2", "r3"], "count": 100},
                   {"id": "R2", "segments": ["r1", "r2", "r4"], "count": 200},
                   {"id": "R3", "segments": ["r1", "r5", "r4"], "count": 400}],
        "segments": {f"r{k}": {"energy_kwh": 0.01 * k, "pedestrians": 10 * k} for k in range(1, 6)},
    }


def four_routes(seed: int = 7):
    """Four overlapping routes from r1 (counts 40/30/20/10) with mean/max energies and densities.

    Returns
    -------
    routes : tuple of Route
    segs : list of str
    mean, mx, dens : dict segment -> kWh (mean), kWh (max), persons
    """
    rng = np.random.default_rng(seed)
    trunk = ["r1", "r2", "r3"]
    paths = [trunk + ["a1", "a2", "a3", "a4"], trunk + ["a1", "b2", "b3"], ["r1", "c1", "c2", "c3", "c4", "c5"],
             ["r1", "c1", "d2", "d3", "a4"]]
    segs = sorted({s for r in paths for s in r})
    mean = dict(zip(segs, rng.uniform(0.0, 0.05, len(segs)).tolist()))
    mx = {s: v * float(rng.uniform(1.0, 1.6)) for s, v in mean.items()}
    dens = dict(zip(segs, rng.uniform(1, 100, len(segs)).tolist()))
    routes = tuple(Route(f"R{k + 1}", tuple(r), c) for k, (r, c) in enumerate(zip(paths, (40, 30, 20, 10))))
    return routes, segs, mean, mx, dens
