"""Validation stage: SUMO replay of held-out trips with pedestrians, strategies compared, report.

Modules: ``strategies`` (the online planners), ``replay`` (libsumo runs, fractional EV
segments, walkers), ``data`` (held-out split, planner knowledge), ``metrics``, ``figures``,
``report``, ``stage`` (:func:`pipeline.validate.stage.validate`).
"""
