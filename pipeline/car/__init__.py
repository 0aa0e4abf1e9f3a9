"""The car side: from a live GPS and battery stream to a mode decision, with the export alone.

Standard library plus pynmea2 / pyserial / python-can / cantools only (no DuckDB, pandas or
numpy on this path), so the package can run on an embedded host.

Modules: ``geometry`` (the export's geometry section: encode on the server, decode on the car),
``policy`` (the export as the runtime sees it), ``streams`` (GPS readers), ``energy`` (CAN /
energy feed), ``matcher`` (online fixed-lag HMM), ``runtime`` (trip state and decisions),
``loop`` (events in, JSON lines out), ``session`` (wiring).

Embedding::

    from pipeline.car.policy import load_policy
    from pipeline.car.runtime import CarRuntime
    from pipeline.car.streams import Fix

    rt = CarRuntime(load_policy("car.kerb", budget_kwh=0.22))
    rt.on_energy(t, used_kwh)              # every battery reading
    decision = rt.on_fix(Fix(t, lat, lon, speed_ms))
"""
