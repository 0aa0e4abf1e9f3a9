"""Value types (dataclasses) shared between stages, one module per domain noun.

``trace`` (raw rows of a GPS/CAN file, a file's yield), ``segment`` (the road network's segments
as computed), ``match`` (a trip's matched segments and the matcher's parameters), ``route``
(driven trips, stored routes), ``schedule`` (an instance, its solution, the schedule table),
``driver`` (the simulated driver's routes and trips).
"""
