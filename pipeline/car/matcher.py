"""Online map matching on the export's segments: an incremental, fixed-lag HMM (pure Python).

The offline matcher (:mod:`pipeline.match`) sees a whole trip; the car sees one fix at a time
and must answer now. This one is Newson & Krumm's HMM run forward:

* candidates: the best projection of the fix on every segment within ``radius_m`` (a uniform
  grid over the segment pieces), at most ``k`` of them;
* emission ``-½ (d / σ)²``; transition ``-|route − straight| / β`` with the route distance
  along the segment graph (a bounded Dijkstra from the previous candidate's segment end);
* the decision uses the best state *now* (the filter's head, no waiting); the smoothed state
  ``lag`` fixes back (the Viterbi back-pointers of the last ``lag`` steps) is kept for scoring.

Memory is bounded: the current candidates and ``lag`` steps of back-pointers. Time per fix is
bounded by ``k²`` transitions and ``k`` Dijkstras of at most ``max_expand`` segments.

Robustness. A fix farther from the last one than the car can drive (``max_speed_ms``) is an
outlier (``status="outlier"``, the state is kept; three in a row and the new place is believed).
No candidate within ``radius_m``: ``off_plan`` (the state is dropped and re-locks on return).
No route from any previous candidate (a dropout longer than ``max_gap_s``, a jump): the HMM
restarts from this fix (``relock``); when nothing the chain reaches is within ``FAR_M`` of the
fix, a candidate within ``NEAR_M`` that no previous one reaches competes at a fixed price
(``RELOCK``), so a lock on a far candidate is let go once a near one appears.
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from dataclasses import dataclass

from pipeline.car.geometry import Geometry


@dataclass(frozen=True)
class MatchStep:
    """The matcher's answer for one fix."""

    status: str                  # ok | relock | off_plan | outlier
    segment: int | None          # index into the geometry (None when off the plan / outlier)
    along_m: float = 0.0         # distance from the segment's start
    dist_m: float = math.inf     # fix to segment
    lagged: int | None = None    # smoothed segment ``lag`` fixes back
    lagged_seq: int = -1         # the fix number that smoothed segment belongs to


class OnlineMatcher:
    """Fixed-lag HMM over the current candidates.

    Parameters
    ----------
    geo : Geometry
    sigma_m : float
        GPS error (emission).
    beta_m : float
        Route-vs-straight tolerance (transition).
    radius_m : float
        Candidate search radius; beyond it the car is off the plan.
    k : int
        Candidates kept per fix.
    lag : int
        Fixes of back-pointers kept (smoothed output this many fixes late).
    max_speed_ms : float
        Faster jumps are outliers.
    max_gap_s : float
        After a longer silence the HMM restarts.
    """

    CELL_M = 50.0
    BACK_TOL_M = 25.0   # standing still: noise may move the projection back a little
    #: While the chain reaches a candidate within FAR_M of the fix (m, 5σ) it holds; else a
    #: candidate it does not reach within NEAR_M (m) may break it (``RELOCK``).
    FAR_M, NEAR_M = 35.0, 10.0
    #: Log-likelihood price of a chain break. When no candidate the chain reaches is within
    #: ``FAR_M`` of the fix (the car came onto the plan by a road outside the section, and the
    #: filter locked on a far neighbour), a candidate no route of the section reaches from the
    #: previous ones and within ``NEAR_M`` competes at the best previous score less this: the far
    #: lock is let go as soon as a near candidate appears. With a reachable candidate within
    #: ``FAR_M``, the chain holds (GPS noise does not break it).
    RELOCK = 10.0

    def __init__(self, geo: Geometry, sigma_m: float = 7.0, beta_m: float = 6.0, radius_m: float = 50.0,
                 k: int = 6, lag: int = 5, max_speed_ms: float = 60.0, max_gap_s: float = 30.0,
                 max_expand: int = 64):
        self.geo = geo
        self.sigma, self.beta, self.radius, self.k, self.lag = sigma_m, beta_m, radius_m, k, lag
        self.max_speed, self.max_gap, self.max_expand = max_speed_ms, max_gap_s, max_expand
        self.length = geo.length
        self.succ = geo.succ
        self._grid: dict[tuple[int, int], list[tuple]] = {}
        c = self.CELL_M
        for s, ln in enumerate(geo.lines):
            cum = 0.0
            for (x0, y0), (x1, y1) in zip(ln, ln[1:]):
                dx, dy = x1 - x0, y1 - y0
                l2 = dx * dx + dy * dy
                piece = (s, x0, y0, dx, dy, l2, cum)
                cum += math.sqrt(l2)
                for gx in range(int(math.floor(min(x0, x1) / c)), int(math.floor(max(x0, x1) / c)) + 1):
                    for gy in range(int(math.floor(min(y0, y1) / c)), int(math.floor(max(y0, y1) / c)) + 1):
                        self._grid.setdefault((gx, gy), []).append(piece)
        self.seq = -1  # fixes matched so far (never reset: ``lagged_seq`` refers to it)
        self.reset()

    # -- state ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the track (a new trip, or the car left the plan)."""
        self._states: list[tuple[int, float, float]] = []   # (segment, along, score)
        self._hist: deque = deque(maxlen=self.lag)           # per step: (segments, backpointers)
        self._last: tuple[float, float, float] | None = None  # (t, x, y) of the last accepted fix
        self._outliers = 0

    # -- candidates ----------------------------------------------------------------------
    def candidates(self, x: float, y: float) -> list[tuple[float, int, float]]:
        """``(distance, segment, along)`` of the nearest ``k`` segments within the radius."""
        c, r = self.CELL_M, self.radius
        best: dict[int, tuple[float, float]] = {}
        grid = self._grid
        for gx in range(int(math.floor((x - r) / c)), int(math.floor((x + r) / c)) + 1):
            for gy in range(int(math.floor((y - r) / c)), int(math.floor((y + r) / c)) + 1):
                for s, x0, y0, dx, dy, l2, cum in grid.get((gx, gy), ()):
                    u = ((x - x0) * dx + (y - y0) * dy) / l2 if l2 > 0 else 0.0
                    u = 0.0 if u < 0.0 else (1.0 if u > 1.0 else u)
                    px, py = x0 + u * dx - x, y0 + u * dy - y
                    d2 = px * px + py * py
                    b = best.get(s)
                    if b is None or d2 < b[0]:
                        best[s] = (d2, cum + u * math.sqrt(l2))
        r2 = r * r
        out = sorted((math.sqrt(d2), s, a) for s, (d2, a) in best.items() if d2 <= r2)
        return out[: self.k]

    def _reach(self, a: int, limit: float) -> dict[int, float]:
        """Distance from the end of segment ``a`` to the start of each segment reachable within ``limit``."""
        dist: dict[int, float] = {}
        heap = [(0.0, b) for b in self.succ[a]]
        heapq.heapify(heap)
        n = 0
        while heap and n < self.max_expand:
            d, b = heapq.heappop(heap)
            if b in dist:
                continue
            dist[b] = d
            n += 1
            nd = d + self.length[b]
            if nd <= limit:
                for c in self.succ[b]:
                    if c not in dist:
                        heapq.heappush(heap, (nd, c))
        return dist

    def path(self, a: int, b: int, limit: float = 500.0) -> list[int] | None:
        """Segments strictly between ``a`` and ``b`` on the shortest route (None: no route within ``limit``)."""
        if b in self.succ[a]:
            return []
        prev: dict[int, int] = {}
        seen: set[int] = set()
        heap = [(0.0, c, a) for c in self.succ[a]]
        heapq.heapify(heap)
        while heap and len(seen) < self.max_expand:
            d, c, p = heapq.heappop(heap)
            if c in seen:
                continue
            seen.add(c)
            prev[c] = p
            if c == b:
                out = []
                while prev[c] != a:
                    c = prev[c]
                    out.append(c)
                return out[::-1]
            nd = d + self.length[c]
            if nd <= limit:
                for e in self.succ[c]:
                    if e not in seen:
                        heapq.heappush(heap, (nd, e, c))
        return None

    # -- one fix -------------------------------------------------------------------------
    def step(self, t: float, x: float, y: float) -> MatchStep:
        """Feed one fix (local metres); the answer for it."""
        last = self._last
        if last is not None and self._states:
            dt = t - last[0]
            jump = math.hypot(x - last[1], y - last[2])
            if jump > 100.0 and jump > self.max_speed * max(dt, 1e-3) and self._outliers < 2:
                self._outliers += 1
                return MatchStep("outlier", None)
        self._outliers = 0
        cands = self.candidates(x, y)
        if not cands:
            self.reset()
            self._last = (t, x, y)
            return MatchStep("off_plan", None)
        self.seq += 1
        inv2s = 0.5 / (self.sigma * self.sigma)
        emis = [-d * d * inv2s for d, _, _ in cands]
        new: list[tuple[int, float, float]] = []
        back: list[int] = []
        status = "ok"
        if self._states and last is not None and t - last[0] <= self.max_gap:
            gc = math.hypot(x - last[1], y - last[2])
            dt = max(t - last[0], 1e-3)
            limit = min(gc * 2.0 + 2.0 * self.radius, self.max_speed * dt + 2.0 * self.radius)
            reach = {}
            for a, _, _ in self._states:
                if a not in reach:
                    reach[a] = self._reach(a, limit)
            for j, (_, b, ob) in enumerate(cands):
                bi, bv = -1, -math.inf
                for i, (a, oa, sc) in enumerate(self._states):
                    if a == b and ob >= oa - self.BACK_TOL_M:
                        route = ob - oa if ob > oa else 0.0
                    else:
                        d0 = reach[a].get(b)
                        if d0 is None:
                            continue
                        route = self.length[a] - oa + d0 + ob
                    if route > limit:
                        continue
                    v = sc - abs(route - gc) / self.beta
                    if v > bv:
                        bi, bv = i, v
                new.append((b, ob, bv + emis[j]))
                back.append(bi)
            # Nothing the chain reaches is within FAR_M of the fix: a candidate it does not reach
            # that lies within NEAR_M may break it, at a price (scores are kept relative to the
            # best previous one, 0).
            if all(cands[j][0] > self.FAR_M for j, bi in enumerate(back) if bi >= 0):
                new = [(b, ob, sc if bi >= 0 or cands[j][0] > self.NEAR_M else emis[j] - self.RELOCK)
                       for j, ((b, ob, sc), bi) in enumerate(zip(new, back))]
            if all(bi < 0 for bi in back):
                new, back, status = [], [], "relock"
        elif self._states or last is not None:
            status = "relock"
        if not new:
            new = [(b, ob, e) for (_, b, ob), e in zip(cands, emis)]
            back = [-1] * len(new)
            self._hist.clear()
        top = max(sc for _, _, sc in new)
        # Dead candidates (no route to them) are dropped; scores are kept relative to the best.
        keep = [(i, (b, ob, sc - top)) for i, (b, ob, sc) in enumerate(new) if sc > -math.inf]
        self._states = [s for _, s in keep]
        self._hist.append(([s[0] for s in self._states], [back[i] for i, _ in keep]))
        self._last = (t, x, y)
        bi = max(range(len(self._states)), key=lambda i: self._states[i][2])
        seg, along, _ = self._states[bi]
        d = next(dd for dd, s, a in cands if s == seg and a == along)
        lag_seg, lag_seq = self._smoothed(bi)
        return MatchStep(status, seg, along, d, lag_seg, lag_seq)

    def _smoothed(self, head: int) -> tuple[int | None, int]:
        """Backtrack the kept back-pointers from the head: the segment ``len(hist) - 1`` fixes back."""
        i = head
        steps = list(self._hist)
        for k in range(len(steps) - 1, 0, -1):
            segs, back = steps[k]
            j = back[i]
            if j < 0:  # the chain starts here (a relock inside the window)
                return segs[i], self.seq - (len(steps) - 1 - k)
            i = j
        return steps[0][0][i], self.seq - (len(steps) - 1)
