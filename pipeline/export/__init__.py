"""Export stage (``kerb export``): a vehicle's plan delivered as one signed, versioned file.

``stage`` (:func:`~pipeline.export.stage.export_vehicle`); the file's content is the plan's
(:mod:`pipeline.plan.vehicle_file`).
"""
