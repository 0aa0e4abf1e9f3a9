"""The shared SUMO harness: one libsumo simulation, the PHEV vehicle type, the EV/petrol mode switch.

Used by the drive-history simulator (:mod:`pipeline.simulate`) and by validation. It wraps
only what both need (:mod:`pipeline.sumo.sim` runs SUMO, :mod:`pipeline.sumo.phev` is the car):

* :class:`Simulation` starts/stops libsumo on a net with the options kerb always wants
  (``--xml-validation never`` because we are offline, a seed, a step length, the emissions
  device on every vehicle, optional ``edgeData`` output counting walking persons);
* :func:`add_phev_type` makes the HBEFA4 plug-in hybrid type whose emission class is
  switched between :data:`PHEV_EV_CLASS` (zero exhaust, electricity in Wh/s) and
  :data:`PHEV_ICE_CLASS` (petrol, no electricity);
* :class:`ModeController` switches the class one step *before* the car enters a segment;
* :func:`read_step` reads the per-step electricity (Wh) and exhaust (mg) of a vehicle.

libsumo holds one simulation per process; :class:`Simulation` refuses to start a second one
while the first is open. SUMO's own XML outputs start with a comment naming the date and
options; :func:`strip_xml_header_comment` removes it so outputs are byte-identical per seed.
"""

from pipeline.sumo.phev import (  # noqa: F401
    PHEV_EV_CLASS,
    PHEV_ICE_CLASS,
    ModeController,
    StepReading,
    add_phev_type,
    read_step,
)
from pipeline.sumo.sim import (  # noqa: F401
    Simulation,
    SumoOptions,
    run_sumo,
    strip_xml_header_comment,
    sumo_binary,
    sumo_home,
    switch_off_long_signal_cycles,
    write_edgedata_additional,
)
