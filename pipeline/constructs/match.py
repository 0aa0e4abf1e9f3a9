"""Value types of map matching: the parameters of a matcher and its result for one trip."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass(frozen=True)
class MatchParams:
    """Parameters of the HMM matcher (None = estimated from the trip's own data).

    Attributes
    ----------
    sigma_m : float, optional
        GPS noise sigma of the emission; default: MAD estimate from the trip.
    beta_m : float, optional
        Transition scale; default: N&K estimate from a first decoding pass.
    radius_m : float, optional
        Candidate search radius; default ``max(35, 5 sigma)``.
    k : int
        Candidates kept per fix. 12, not 8: both directions of a two-way road are separate
        candidates, so 8 held about 4 roads, and at Dublin's joined junctions the true short
        connector fell out (simulated 5 s / 10 m: precision 0.987 -> 0.990; 16 gives the same
        as 12). Still 1.7-1.9x fastmm's fixes/s (bench match, part 3).
    collapse_m : float, optional
        Fixes closer than this to the last kept fix are collapsed (stationary / crawling);
        default ``min(sigma, 10)`` with a given sigma, else 5 m (collapsing comes first).
    reverse_tol_m : float, optional
        Backward movement along the same segment taken as noise; default ``min(2 sigma, 30)``.
    bound_factor, bound_slack_m : float
        Route search bound = straight distance x factor + slack. 1.5 x + 100 m beat
        2 x + 150 m on Kubicka (track 2: precision 0.951 -> 0.996) and on Dublin at 15 s, and
        searches less: a route that long is a detour the fixes would show.
    max_speed_mps : float
        A fix reached faster than this cannot be linked (a fix jumping across the city).
    max_skip : int
        Up to ``max_skip - 1`` unlinkable fixes in a row are skipped as outliers before the
        trip is split.
    max_gap_s, breakage_m : float
        A longer time gap or straight jump splits the trip into pieces.
    uturn_penalty_m : float
        Extra route cost of a U-turn onto the reverse twin.
    min_fixes : int
        Trips with fewer usable fixes get status ``too_few_fixes``.
    """

    sigma_m: float | None = None
    beta_m: float | None = None
    radius_m: float | None = None
    k: int = 12
    collapse_m: float | None = None
    reverse_tol_m: float | None = None
    bound_factor: float = 1.5
    bound_slack_m: float = 100.0
    max_speed_mps: float = 70.0
    max_skip: int = 4
    max_gap_s: float = 180.0
    breakage_m: float = 2000.0
    uturn_penalty_m: float = 30.0
    min_fixes: int = 2

    def as_dict(self) -> dict:
        """Plain dict (for the run log)."""
        return asdict(self)


@dataclass
class TripMatch:
    """Matching result of one trip.

    Attributes
    ----------
    vehicle_id, trip_id : str
    status : str
        ``ok`` (one piece), ``split`` (several pieces), ``partial`` (under 80 % of the fixes
        matched: outliers or off-network stretches), ``off_network`` (no fix near a road),
        ``too_few_fixes`` (fewer than ``min_fixes`` fixes), ``unmatched`` (fixes near roads
        but no two of them could be linked by a route).
    n_fixes : int
        Fixes of the trip.
    n_matched : int
        Fixes that ended in a matched piece.
    n_pieces : int
        Matched pieces (each with >= 2 fixes).
    score : float
        Quality in [0, 1]: share of fixes matched x mean emission likelihood ratio
        ``exp(-0.5 (d / sigma)^2)`` over matched fixes.
    mean_dist_m : float
        Mean fix-to-road distance of matched fixes.
    sigma_m, beta_m : float
        The values used.
    rows : list of tuple
        ``(seq, segment_index, t_enter, t_exit, piece, fraction, n_fixes)``; times in epoch
        seconds, ``segment_index`` into the network's arrays.
    message : str
    """

    vehicle_id: str
    trip_id: str
    status: str
    n_fixes: int
    n_matched: int = 0
    n_pieces: int = 0
    score: float = 0.0
    mean_dist_m: float = float("nan")
    sigma_m: float = float("nan")
    beta_m: float = float("nan")
    rows: list = field(default_factory=list)
    message: str = ""
