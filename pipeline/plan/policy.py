"""The adaptive budget-safe policy the car runs (the shipped default).

Two parts, both solved by the same Bellman recursion (:mod:`pipeline.plan.bellman`):

* **on the stored routes** — the trie of the routes from their first segment: a node is the
  prefix driven since ignition, P(child | node) comes from the route counts (per hour: the trips
  near that hour of day, shrunk to the all-day counts; pooled over the nodes whose last
  :data:`CONTEXT_K` segments agree, so that trips which started one segment apart or differ in a
  connector count together, :mod:`pipeline.plan.branching`) and a
  route ending at the node is a terminal child of value 0. The exact policy gives one threshold a_n per node
  and hour: x = clamp((E − a_n)/c_n, 0, 1).
* **off them** — when the prefix leaves the trie, the first-order Markov model of the driver's
  turns (table ``transitions``): the chain unrolled :data:`MARKOV_DEPTH` segments deep, the same
  recursion on an energy grid (:func:`markov_thresholds`), one threshold per (segment, hour).

The planned cost c_n is by default the segment's mean EV energy ē_mean (``cost="max"``: ē_max;
``reserve_share`` adds a share of its realisation reserve r_n, the allowance Robust keeps,
:mod:`pipeline.mine.allowance`; ``cost_sd`` adds k spreads of one traversal's EV energy,
:meth:`pipeline.plan.knowledge.PlanKnowledge.spread`), and every threshold is at least
``floor_share`` × r_n (default 1), :mod:`pipeline.plan.cost` (with what each choice measured).
Budget safety rests on neither: the car's runtime stops electric driving once the trip's energy
is spent (the guard ``kerb validate`` applies to the shipped policy too).

The weight w_n is pluggable (:data:`pipeline.plan.knowledge.WEIGHTS`): by default
:data:`DEFAULT_WEIGHT`, d_s(hour) × the segment's mined petrol NOx (what driving it electric
avoids); ``ev_energy`` is the paper's d_s·ē_s. In the Dublin core the NOx weight gives the larger
realised reduction (headline +38 % vs +33 %, second history +38 % vs +23 %, ``policy_lab``).

Thresholds are quantised *upwards* to a grid of ``quantum_kwh`` (stored as uint16, 65535 =
never electric) and costs rounded up to float32 here, in the planner, so the file the car reads
holds exactly these numbers and the car's x equals the planner's.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
import multiprocessing as mp

import numpy as np

from pipeline.plan.bellman import solve_tree
from pipeline.plan.branching import hourly_prob, pooled
from pipeline.plan.cost import (COST_SD, DEFAULT_COST, FLOOR_SHARE, FLOOR_WAIT, RESERVE_SHARE, floor_reserve,
                               segment_costs)
from pipeline.plan.knowledge import HOURS, WEIGHTS, PlanKnowledge

#: Depth of the Markov chain unrolled for the fallback (segments ahead).
MARKOV_DEPTH = 40
#: Energy grid of the fallback DP: points and top (kWh).
MARKOV_GRID = 161
MARKOV_TOP_KWH = 0.8
#: Energy never planned (kWh), added to every threshold. It was 10 Wh before the car's budget
#: guard existed (a wait the training passes never showed overran a trip by 3.3 Wh with 5 Wh);
#: with the guard the margin is only budget given away: 0 by default (``policy_lab``, Dublin
#: headline: budget used 94 % -> 99 %, reduction vs None-Opt +33 % -> +38 %, 0 trips over).
MARGIN_KWH = 0.0
#: Threshold codes the largest finite threshold is spread over (a quantum of max/4000: the car's
#: x is within quantum/c_n of the plan's, about 1 % for a 0.2 kWh threshold, and the file stays
#: small: the codes are most of it).
QUANTUM_CODES = 4000
#: The shipped policy's weight (a name in :data:`pipeline.plan.knowledge.WEIGHTS`).
DEFAULT_WEIGHT = "exhaust"
#: Hour-dependent branch probabilities (:mod:`pipeline.plan.branching`): kernel width (hours;
#: None = all-day probabilities) and the all-day prior (pseudo-trips). ``policy_lab``: exposure
#: summed over the Dublin headline's 50 held-out trips −0.3 %, median reduction unchanged; second
#: history (5 trips) median +37.6 % -> +39.2 % vs None-Opt.
HOUR_KERNEL_H: float | None = 2.0
HOUR_PRIOR = 4.0
#: Branch counts pooled over trie nodes with the same last k segments
#: (:func:`pipeline.plan.branching.pooled`; None: each node's own counts). On the second Dublin
#: history the 35 training trips start on one of two segments (the home segment matched or not),
#: so the trie holds every route twice with half the counts. ``policy_lab``: exposure summed over
#: the held-out trips, second history 167.2k -> 165.3k (k = 4, 8, 16 alike; step level 164.6k ->
#: 162.6k), headline unchanged (82.2k both), medians unchanged.
CONTEXT_K: int | None = 8
#: uint16 code of "never electric" (threshold beyond the grid).
NEVER = 65535


@dataclass
class Trie:
    """The stored routes as a prefix tree (a parent always before its children)."""

    seg: list[str] = field(default_factory=list)
    parent: list[int] = field(default_factory=list)
    count: list[float] = field(default_factory=list)
    end: list[float] = field(default_factory=list)
    child: dict[tuple[int, str], int] = field(default_factory=dict)

    @classmethod
    def of(cls, routes) -> "Trie":
        """Trie of (route_id, segments, count) rows."""
        t = cls()
        for _, segs, c in routes:
            if c <= 0 or not segs:
                continue
            node = -1
            for s in segs:
                nxt = t.child.get((node, s))
                if nxt is None:
                    nxt = t.child[(node, s)] = len(t.seg)
                    t.seg.append(s)
                    t.parent.append(node)
                    t.count.append(0.0)
                    t.end.append(0.0)
                t.count[nxt] += c
                node = nxt
            t.end[node] += c
        return t

    def prob(self, context_k: int | None = None) -> np.ndarray:
        """P(n | parent(n)) from the counts (root children: share of all routes; ``context_k``:
        pooled over the nodes with the same last k segments, :func:`pipeline.plan.branching.pooled`)."""
        return pooled(self, self.count, context_k)[0]

    def walk(self, prefix) -> int | None:
        """Node of ``prefix`` (segments since ignition), None when it leaves the trie."""
        node = -1
        for s in prefix:
            node = self.child.get((node, s))
            if node is None:
                return None
        return node


@dataclass
class Policy:
    """The planned policy: what :mod:`pipeline.plan.vehicle_file` writes and :mod:`pipeline.vehicle` reads.

    Attributes
    ----------
    trie : Trie
    cost : ndarray (N,)
        c_n, float32-exact (rounded up).
    a_code : ndarray (N, 24) uint16
        Thresholds in units of ``quantum_kwh`` (rounded up); :data:`NEVER` = never electric.
    fb_segments : list of str
        Segments with a Markov fallback threshold.
    fb_cost, fb_code : ndarray
        The same for the fallback, (M,) and (M, 24).
    quantum_kwh : float
    a_exact, fb_exact : ndarray
        The unquantised thresholds (for the tests and the bench).
    params : dict
        How it was made (cost, weight, reserve, grid).
    """

    trie: Trie
    cost: np.ndarray
    a_code: np.ndarray
    fb_segments: list[str]
    fb_cost: np.ndarray
    fb_code: np.ndarray
    quantum_kwh: float
    a_exact: np.ndarray
    fb_exact: np.ndarray
    params: dict = field(default_factory=dict)

    def threshold(self, code) -> np.ndarray:
        """kWh of uint16 codes (inf for :data:`NEVER`), as the car computes them."""
        code = np.asarray(code)
        return np.where(code == NEVER, np.inf, code.astype(float) * self.quantum_kwh)


def _f32_up(v: np.ndarray) -> np.ndarray:
    """float32 values >= v (so a cost never shrinks in the file)."""
    f = np.asarray(v, dtype=np.float32)
    low = f.astype(float) < np.asarray(v, float)
    f[low] = np.nextafter(f[low], np.float32(np.inf))
    return f.astype(float)


def _quantise(a: np.ndarray, q: float) -> np.ndarray:
    code = np.ceil(np.asarray(a, float) / q - 1e-12)
    code = np.where(np.isfinite(code), code, NEVER)
    return np.clip(code, 0, NEVER).astype(np.uint16)


def markov_thresholds(succ: dict[str, dict[str, float]], segs: list[str], cost: np.ndarray,
                      weight: np.ndarray, depth: int = MARKOV_DEPTH, grid: int = MARKOV_GRID,
                      top_kwh: float = MARKOV_TOP_KWH) -> np.ndarray:
    """Thresholds a_s of the Bellman policy on the Markov chain unrolled ``depth`` steps.

    V_0 = 0; V_k(s, ·) = sup-convolution of G = Σ_t P(t | s)·V_{k−1}(t, ·) with the piece
    (w_s/c_s, c_s), each V kept as its values on ``grid`` energies in [0, top]: a concave
    piecewise-linear lower bound of the exact value (the chord of a concave function), so the
    thresholds are those of a slightly pessimistic future; a_s >= 0 keeps them budget-safe.

    Parameters
    ----------
    succ : dict
        segment -> {next segment: probability} (``''`` = the trip ends, value 0).
    segs : list of str
        The chain's states; ``cost``, ``weight`` aligned with them, weight (H, M).

    Returns
    -------
    ndarray (H, M)
        Thresholds (kWh); inf where even the top of the grid leaves G steeper than w/c.
    """
    # scipy: start-up time; only this computation needs it
    import scipy.sparse as sp

    m = len(segs)
    idx = {s: i for i, s in enumerate(segs)}
    rows, cols, vals = [], [], []
    for s, nxt in succ.items():
        if s not in idx:
            continue
        for t, p in nxt.items():
            if t in idx:
                rows.append(idx[s])
                cols.append(idx[t])
                vals.append(p)
    P = sp.csr_matrix((vals, (rows, cols)), shape=(m, m))
    e = np.linspace(0.0, top_kwh, grid)
    step = e[1] - e[0]
    weight = np.atleast_2d(weight)
    out = np.full(weight.shape, np.inf)
    c = np.asarray(cost, float)
    for h in range(weight.shape[0]):
        r = np.divide(weight[h], c, out=np.zeros(m), where=c > 0)
        V = np.zeros((m, grid))
        a = np.zeros(m)
        for _ in range(depth):
            G = P @ V
            slope = np.diff(G, axis=1) / step              # (m, grid-1), non-increasing
            steep = slope > r[:, None] + 1e-12 * np.abs(r[:, None])  # ties: spent now (as in the trie DP)
            n_steep = steep.sum(axis=1)
            a = np.where(n_steep >= grid - 1, np.inf, n_steep * step)
            # V(E) = G(min(E, a)) + r·clip(E − a, 0, c) + [G(E − c) − G(a)] beyond a + c
            a_g = np.minimum(a, top_kwh)
            G_a = _interp_rows(G, a_g / step)
            y = np.clip(e[None, :] - a_g[:, None], 0.0, c[:, None])
            head = np.where(e[None, :] <= a_g[:, None], G, G_a[:, None] + r[:, None] * y)
            shifted = _interp_rows(G, np.maximum(e[None, :] - c[:, None], 0.0) / step)
            beyond = e[None, :] >= (a_g + c)[:, None]
            V = np.where(beyond, shifted + (r * c)[:, None], head)
            zero = c <= 0
            if zero.any():
                V[zero] = G[zero] + weight[h][zero, None]
                a[zero] = 0.0
        out[h] = a
    return out


def _interp_rows(G: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Row-wise linear interpolation of G at fractional grid positions (1-D per row or 2-D)."""
    n = G.shape[1]
    pos = np.clip(pos, 0.0, n - 1)
    lo = np.minimum(np.floor(pos).astype(np.int64), n - 2)
    fr = pos - lo
    rows = np.arange(G.shape[0]).reshape((-1,) + (1,) * (pos.ndim - 1))
    return G[rows, lo] * (1 - fr) + G[rows, lo + 1] * fr


def build_policy(k: PlanKnowledge, weight: str = DEFAULT_WEIGHT, cost: str = DEFAULT_COST, cost_scale: float = 1.0,
                 reserve_scale: float = 1.0, quantum_kwh: float | None = None,
                 markov_depth: int = MARKOV_DEPTH, margin_kwh: float = MARGIN_KWH,
                 reserve_share: float = RESERVE_SHARE, workers: int = 1,
                 hour_kernel_h: float | None = HOUR_KERNEL_H, hour_prior: float = HOUR_PRIOR,
                 cost_sd: float = COST_SD, floor_share: float = FLOOR_SHARE,
                 context_k: int | None = CONTEXT_K, floor_wait: bool = FLOOR_WAIT) -> Policy:
    """Plan the adaptive policy of one vehicle: every trie node and fallback segment × 24 hours.

    Parameters
    ----------
    k : PlanKnowledge
    weight : str
        Name in :data:`pipeline.plan.knowledge.WEIGHTS` (w_n), default :data:`DEFAULT_WEIGHT`.
    cost : {"mean", "max"}
        c_n = ē_mean (default) or ē_max, times ``cost_scale``.
    floor_share : float
        Share of r_n every threshold is at least (the energy the policy never spends on entering
        the segment; :data:`FLOOR_SHARE`).
    cost_sd : float
        Spreads of one traversal's EV energy added to c_n (:func:`segment_costs`).
    reserve_scale : float
        Multiplies the realisation reserve r_n (in c_n and the threshold floor, by their shares).
    reserve_share : float
        Share of r_n in c_n (default 0; 1: the plan counts the whole reserve as spent). The floor
        (``floor_share``) applies whatever the share.
    workers : int
        Processes the 24 hours of the trie DP are spread over (forked; 1 = here).
    hour_kernel_h, hour_prior : float
        Branch probabilities per hour (:func:`pipeline.plan.branching.hourly_prob`); None: all day.
    floor_wait : bool
        Whether the threshold floor holds the wait part of r_n (the electric idling of a stop in
        front; :data:`pipeline.plan.cost.FLOOR_WAIT`); False for a car that drives petrol while
        standing, where only the head's part of r_n can still be spent beyond x·c_n.
    context_k : int, optional
        Branch counts pooled over the nodes with the same last ``context_k`` segments
        (:func:`pipeline.plan.branching.pooled`); None: each node's own.
    margin_kwh : float
        Energy the policy never plans to spend (added to every threshold): a guard against
        realised costs beyond x·c_n on the last segments of a trip.
    quantum_kwh : float, optional
        Threshold grid; default: the largest finite threshold / :data:`QUANTUM_CODES`, rounded
        up to 1e-5 kWh.

    Returns
    -------
    Policy
    """
    if weight not in WEIGHTS:
        raise ValueError(f"unknown weight {weight!r} (known: {', '.join(WEIGHTS)})")
    wfun = WEIGHTS[weight]
    routes = k.trip_routes or k.routes  # routes since ignition (pieces of a trip joined)
    trie = Trie.of(routes)
    c, r = segment_costs(k, trie.seg, cost, cost_scale, reserve_scale, reserve_share, cost_sd)
    c = _f32_up(c)
    if hour_kernel_h is None:
        prob = np.tile(trie.prob(context_k), (HOURS, 1))
    else:
        prob = hourly_prob(trie, routes, k.trip_hours if k.trip_routes else {}, hour_kernel_h, hour_prior, context_k)
    W = np.array([wfun(k, trie.seg, h) for h in range(HOURS)])
    a = _trie_thresholds(trie, prob, c, W, workers)
    a = np.maximum(a, floor_share * floor_reserve(k, trie.seg, r, reserve_scale, floor_wait)[:, None]) + margin_kwh
    fb_segs, fb_c, fb_a = [], np.zeros(0), np.zeros((0, HOURS))
    succ = _successors(k)
    # The car re-anchors on the trie wherever a stored route passes the segment, so the fallback
    # is needed (and stored) only for the other segments; the chain is solved over what they reach.
    sources = sorted(set(succ) - set(trie.seg))
    if sources:
        states = _reachable(succ, sources, markov_depth)
        st_c, st_r = segment_costs(k, states, cost, cost_scale, reserve_scale, reserve_share, cost_sd)
        st_c = _f32_up(st_c)
        W = np.array([wfun(k, states, h) for h in range(HOURS)])
        st_a = np.maximum(markov_thresholds(succ, states, st_c, W, depth=markov_depth).T,
                          floor_share * floor_reserve(k, states, st_r, reserve_scale, floor_wait)[:, None]) + margin_kwh
        n_src = len(sources)  # _reachable lists them first
        fb_segs, fb_c, fb_a = sources, st_c[:n_src], st_a[:n_src]
    finite = np.concatenate([a[np.isfinite(a)], fb_a[np.isfinite(fb_a)], [0.0]])
    q = quantum_kwh or max(1e-5, float(np.ceil(finite.max() / QUANTUM_CODES / 1e-5)) * 1e-5)
    params = {"weight": weight, "cost": cost, "cost_scale": cost_scale, "reserve_scale": reserve_scale,
              "margin_kwh": margin_kwh, "reserve_share": reserve_share, "cost_sd": cost_sd, "floor_share": floor_share,
              "floor_wait": floor_wait,
              "markov_depth": markov_depth, "markov_grid": MARKOV_GRID, "markov_top_kwh": MARKOV_TOP_KWH,
              "hour_kernel_h": hour_kernel_h, "hour_prior": hour_prior if hour_kernel_h is not None else None,
              "context_k": context_k}
    return Policy(trie=trie, cost=c, a_code=_quantise(a, q), fb_segments=fb_segs, fb_cost=fb_c,
                  fb_code=_quantise(fb_a, q), quantum_kwh=q, a_exact=a, fb_exact=fb_a, params=params)


def _solve_hours(args) -> list[np.ndarray]:
    parent, probs, cost, weights = args
    return [solve_tree(parent, p, cost, w)[0] for p, w in zip(probs, weights)]


def _trie_thresholds(trie: Trie, prob: np.ndarray, cost: np.ndarray, W: np.ndarray, workers: int) -> np.ndarray:
    """a (N, H): the exact DP of every distinct hour (hours with equal weights and branch
    probabilities, ``prob`` (H, N), solved once)."""
    keys = {}
    for h in range(W.shape[0]):
        keys.setdefault(W[h].tobytes() + prob[h].tobytes(), []).append(h)
    distinct = [hs[0] for hs in keys.values()]
    if workers > 1 and len(distinct) > 1:
        chunks = [distinct[i::workers] for i in range(workers)]
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("fork")) as ex:
            parts = list(ex.map(_solve_hours, [(trie.parent, prob[ch], cost, W[ch]) for ch in chunks]))
        solved = {h: a for ch, part in zip(chunks, parts) for h, a in zip(ch, part)}
    else:
        solved = dict(zip(distinct, _solve_hours((trie.parent, prob[distinct], cost, W[distinct]))))
    a = np.zeros((len(trie.seg), W.shape[0]))
    for hs in keys.values():
        for h in hs:
            a[:, h] = solved[hs[0]]
    return a


def _reachable(succ: dict[str, dict[str, float]], sources: list[str], depth: int) -> list[str]:
    """``sources`` first, then every segment the chain reaches from them within ``depth`` steps."""
    seen = dict.fromkeys(sources)
    frontier = list(sources)
    for _ in range(depth):
        nxt = []
        for s in frontier:
            for t in succ.get(s, {}):
                if t and t not in seen:
                    seen[t] = None
                    nxt.append(t)
        frontier = nxt
    return list(seen)


def _successors(k: PlanKnowledge) -> dict[str, dict[str, float]]:
    """First-order next-segment distributions of the Markov model (``''`` = trip ends)."""
    m = k.markov
    if m is None:
        return {}
    froms = sorted({a for (ctx, a, _), n in m.counts.items() if not ctx and n > 0})
    return {a: m.next_distribution([a]) for a in froms}
