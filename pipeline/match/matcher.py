"""The matcher interface and its HMM implementation.

A :class:`Matcher` turns one trip's fixes into a :class:`~pipeline.constructs.match.TripMatch`;
the stage only talks to this interface, so another backend (e.g. a C++ one) can replace the HMM
without touching the stage, the workers or the tables.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from pipeline.constructs.match import MatchParams, TripMatch
from pipeline.geometry import to_lonlat
from pipeline.match.candidates import find_candidates
from pipeline.match.compact import MatchNetwork
from pipeline.match.hmm import estimate_sigma
from pipeline.match.routing import Router
from pipeline.match.trip import NO_CANDIDATES, match_kernel


def sigma_from_fixes(net: MatchNetwork, xy: np.ndarray, max_fixes: int = 2000) -> float:
    """N&K's MAD sigma from the nearest-road distances of (a subsample of) fixes."""
    xy = xy[np.isfinite(xy).all(axis=1)]
    step = max(1, len(xy) // max_fixes)
    _, _, _, dist = find_candidates(net, xy[::step], 60.0, 1)
    return estimate_sigma(dist)


class Matcher(Protocol):
    """What the stage needs from a map matcher."""

    net: MatchNetwork

    def match(self, vehicle_id: str, trip_id: str, t: np.ndarray, lon: np.ndarray,
              lat: np.ndarray, sigma_m: float | None = None) -> TripMatch:
        """Match one trip (fixes in time order, ``t`` in epoch seconds).

        ``sigma_m`` overrides the parameters' sigma (the stage passes a per-vehicle estimate).
        """
        ...


class HmmMatcher:
    """Newson & Krumm HMM over the segment graph (see :mod:`pipeline.match.hmm`).

    Parameters
    ----------
    net : MatchNetwork
    params : MatchParams, optional
    """

    #: Beta of the first pass when beta is estimated, and of trips too short to estimate it (m).
    BETA0 = 2.0
    #: Fewest decoded transitions for a per-trip beta estimate (a median of a handful of
    #: residuals of a first pass is noise: on sparse 30 s trips it made beta 10x too large).
    MIN_BETA_SAMPLES = 30
    #: Below this share of matched fixes a trip is ``partial``.
    PARTIAL = 0.8
    #: Search radius when sigma is still unknown (m); covers sigma up to 12 m in one search.
    SIGMA_SEARCH_M = 60.0
    #: Search bound when rebuilding the route between two decoded fixes (Viterbi proved one).
    ROUTE_LIMIT_M = 20000.0

    def __init__(self, net: MatchNetwork, params: MatchParams | None = None):
        self.net = net
        self.params = params or MatchParams()
        self.router = Router(net, uturn_penalty_m=self.params.uturn_penalty_m)
        self._grid_args = (net.xy, net.geom_length, net.length, *net.grid.kernel_args())
        self._router_args = self.router.kernel_args()

    def warm_up(self) -> None:
        """Load (or compile) every kernel by matching two fixes on the first segment."""
        net = self.net
        xy = net.xy[np.minimum([0, 1], len(net.xy) - 1)]
        lon, lat = to_lonlat(net.crs).transform(xy[:, 0], xy[:, 1])
        self.match("warm-up", "warm-up", np.array([0.0, 1.0]), lon, lat)

    # -- one trip -----------------------------------------------------------------------
    def match(self, vehicle_id, trip_id, t, lon, lat, sigma_m=None) -> TripMatch:
        """Match one trip; never raises for bad fixes (the status says what happened).

        ``sigma_m`` overrides ``params.sigma_m`` (e.g. a per-vehicle estimate).
        """
        p = self.params
        t = np.ascontiguousarray(t, np.float64)
        n = len(t)
        res = TripMatch(vehicle_id=vehicle_id, trip_id=trip_id, status="ok", n_fixes=n)
        if n < max(p.min_fixes, 1):  # the kernel needs at least one fix
            res.status = "too_few_fixes"
            res.message = f"{n} fix(es); at least {p.min_fixes} needed"
            return res
        xy = self.net.to_metric(lon, lat)
        if not np.isfinite(xy).all():
            res.status = "off_network"
            res.message = "coordinates outside the network's projection"
            return res
        sigma = sigma_m if sigma_m is not None else p.sigma_m
        code, sigma, beta, radius, rows, n_pieces, matched, n_out, mean_d, mean_like = match_kernel(
            np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1]), t, _nan(sigma),
            _nan(p.collapse_m), _nan(p.radius_m), _nan(p.beta_m), _nan(p.reverse_tol_m), p.k,
            self.BETA0, self.MIN_BETA_SAMPLES, self.SIGMA_SEARCH_M, p.bound_factor, p.bound_slack_m,
            p.max_speed_mps, p.max_gap_s, p.breakage_m, p.max_skip, self.ROUTE_LIMIT_M,
            self._grid_args, self._router_args)
        res.sigma_m = sigma
        if code == NO_CANDIDATES:
            res.status = "off_network"
            res.message = f"no road within {radius:.0f} m of any fix"
            return res
        res.beta_m = beta
        self._result(res, rows, n_pieces, matched, n_out, mean_d, mean_like)
        return res

    # -- helpers ------------------------------------------------------------------------

    def _result(self, res, rows, n_pieces, matched, n_out, mean_d, mean_like):
        seg, te, tx, piece, frac, cnt = (a.tolist() for a in rows)
        res.rows = list(zip(range(len(seg)), seg, te, tx, piece, frac, cnt))
        res.n_pieces = n_pieces
        res.n_matched = matched
        if n_pieces == 0:
            res.status = "unmatched"
            res.message = "no two consecutive fixes could be linked by a route"
            return
        res.mean_dist_m = mean_d
        res.score = matched / res.n_fixes * mean_like
        res.status = "ok" if n_pieces == 1 else "split"
        notes = []
        if n_pieces > 1:
            notes.append(f"{n_pieces} pieces (gaps or unreachable steps)")
        if n_out:
            notes.append(f"{n_out} outlier fix(es) skipped")
        if matched < self.PARTIAL * res.n_fixes:
            res.status = "partial"
            notes.append(f"only {matched} of {res.n_fixes} fixes matched")
        res.message = "; ".join(notes)
        if not math.isfinite(res.score):
            res.score = 0.0


def _nan(v: float | None) -> float:
    """None -> NaN (the kernel's "estimate it")."""
    return math.nan if v is None else float(v)
