"""Drive-history simulator: a PHEV driver's GPS, CAN and ground truth made in SUMO.

Modules in data-flow order: :mod:`driver` (home, habitual routes, calendar), :mod:`drive`
(libsumo run), :mod:`gps` and :mod:`can` (sensor files), :mod:`truth` (ground-truth Parquet),
:mod:`pedestrians` (walking persons, edgeData), :mod:`run` (the stage tying them together).
"""
