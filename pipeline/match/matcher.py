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
from pipeline.match.candidates import find_candidates
from pipeline.match.compact import MatchNetwork
from pipeline.match.hmm import collapse_stationary, estimate_beta, estimate_sigma, viterbi
from pipeline.match.routing import Router
from pipeline.match.times import piece_rows


def _within(ptr, cseg, coff, cdist, radius):
    """Keep the candidates within ``radius`` (they are sorted nearest first per fix)."""
    ok = cdist <= radius
    c = np.r_[0, np.cumsum(ok)]
    return c[ptr].astype(np.int64), cseg[ok], coff[ok], cdist[ok]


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

    def __init__(self, net: MatchNetwork, params: MatchParams | None = None):
        self.net = net
        self.params = params or MatchParams()
        self.router = Router(net, uturn_penalty_m=self.params.uturn_penalty_m)

    # -- one trip -----------------------------------------------------------------------
    def match(self, vehicle_id, trip_id, t, lon, lat, sigma_m=None) -> TripMatch:
        """Match one trip; never raises for bad fixes (the status says what happened).

        ``sigma_m`` overrides ``params.sigma_m`` (e.g. a per-vehicle estimate).
        """
        p = self.params
        t = np.asarray(t, np.float64)
        n = len(t)
        res = TripMatch(vehicle_id=vehicle_id, trip_id=trip_id, status="ok", n_fixes=n)
        if n < p.min_fixes:
            res.status = "too_few_fixes"
            res.message = f"{n} fix(es); at least {p.min_fixes} needed"
            return res
        xy = self.net.to_metric(lon, lat)
        if not np.isfinite(xy).all():
            res.status = "off_network"
            res.message = "coordinates outside the network's projection"
            return res
        sigma = sigma_m if sigma_m is not None else p.sigma_m
        # Stationary fixes are collapsed before anything else looks at them; without a sigma
        # yet, 5 m (a parked receiver's wander) is the radius.
        collapse = p.collapse_m if p.collapse_m is not None else (min(sigma, 10.0) if sigma else 5.0)
        rep, keep = collapse_stationary(xy[:, 0], xy[:, 1], collapse)
        last = np.r_[keep[1:] - 1, n - 1]
        kxy = xy[keep]
        if sigma is None:
            # One search serves both: the nearest-road distances give sigma (N&K's MAD), then
            # the candidates are cut to the radius that sigma implies.
            ptr, cseg, coff, cdist = find_candidates(self.net, kxy, self.SIGMA_SEARCH_M, p.k)
            sigma = estimate_sigma(cdist[ptr[:-1][np.diff(ptr) > 0]])
        else:
            ptr = None
        radius = p.radius_m if p.radius_m is not None else max(35.0, 5.0 * sigma)
        if ptr is None or radius > self.SIGMA_SEARCH_M:
            ptr, cseg, coff, cdist = find_candidates(self.net, kxy, radius, p.k)
        elif radius < self.SIGMA_SEARCH_M:
            ptr, cseg, coff, cdist = _within(ptr, cseg, coff, cdist, radius)
        rtol = p.reverse_tol_m if p.reverse_tol_m is not None else min(2.0 * sigma, 30.0)
        has = np.diff(ptr) > 0
        if not has.any():
            res.status = "off_network"
            res.message = f"no road within {radius:.0f} m of any fix"
            res.sigma_m = sigma
            return res
        # Fixes without candidates drop out of the HMM (their neighbours are linked directly).
        kf = np.flatnonzero(has)
        ptr_k = np.r_[0, np.cumsum(np.diff(ptr)[kf])].astype(np.int64)
        fx, fy = xy[keep[kf], 0], xy[keep[kf], 1]
        ft = t[keep[kf]]
        run = lambda beta: viterbi(  # noqa: E731
            ptr_k, cseg, coff, cdist, fx, fy, ft, sigma, beta, p.bound_factor, p.bound_slack_m,
            p.max_speed_mps, p.max_gap_s, p.breakage_m, rtol, p.max_skip, *self.router.kernel_args())
        beta = p.beta_m if p.beta_m is not None else self.BETA0
        out = run(beta)
        if p.beta_m is None:
            resid = self._residuals(out, fx, fy)
            est = estimate_beta(resid) if len(resid) >= self.MIN_BETA_SAMPLES else beta
            # Accuracy is flat in beta within a factor ~2 (1 s: beta 2 and 4 score the same),
            # so a second decoding is worth it only for a clearly different estimate.
            if abs(est - beta) > 0.5 * beta:
                beta = est
                out = run(beta)
        res.sigma_m, res.beta_m = sigma, beta
        self._assemble(res, kf, keep, last, rep, t, out, cseg, coff, cdist, sigma)
        return res

    # -- helpers ------------------------------------------------------------------------

    @staticmethod
    def _residuals(out, fx, fy) -> np.ndarray:
        """|d_route - d_gc| of the decoded transitions (inside pieces, skipped fixes left out)."""
        choice, start = out[0], out[1]
        used = np.flatnonzero(choice >= 0)
        linked = ~start[used[1:]]
        a, b = used[:-1][linked], used[1:][linked]
        dgc = np.hypot(fx[b] - fx[a], fy[b] - fy[a])
        return np.abs(out[3][choice[b]] - dgc)

    def _assemble(self, res, kf, keep, last, rep, t, out, cseg, coff, cdist, sigma):
        choice, start, _, _, stay = out
        n_rep = np.bincount(rep, minlength=len(keep))
        used = np.flatnonzero(choice >= 0)  # skipped outliers are not part of any piece
        starts = np.flatnonzero(start[used])
        ends = np.r_[starts[1:], len(used)]
        seq = 0
        piece = 0
        matched = 0
        like = []
        for s, e in zip(starts, ends):
            if e - s < 2:
                continue
            c = choice[used[s:e]]
            kidx = kf[used[s:e]]
            nf = n_rep[kidx].astype(np.int64)
            rows = piece_rows(self.router, cseg[c], coff[c], t[keep[kidx]], t[last[kidx]], nf, stay[c])
            for sidx, te, tx, fr, cnt in rows:
                res.rows.append((seq, sidx, te, tx, piece, fr, cnt))
                seq += 1
            matched += int(nf.sum())
            like.append(cdist[c])
            piece += 1
        res.n_pieces = piece
        res.n_matched = matched
        if piece == 0:
            res.status = "unmatched"
            res.message = "no two consecutive fixes could be linked by a route"
            return
        d = np.concatenate(like)
        res.mean_dist_m = float(d.mean())
        res.score = float(matched / res.n_fixes * np.mean(np.exp(-0.5 * (d / sigma) ** 2)))
        res.status = "ok" if piece == 1 else "split"
        notes = []
        if piece > 1:
            notes.append(f"{piece} pieces (gaps or unreachable steps)")
        n_out = int((choice < 0).sum())
        if n_out:
            notes.append(f"{n_out} outlier fix(es) skipped")
        if matched < self.PARTIAL * res.n_fixes:
            res.status = "partial"
            notes.append(f"only {matched} of {res.n_fixes} fixes matched")
        res.message = "; ".join(notes)
        if not math.isfinite(res.score):
            res.score = 0.0
