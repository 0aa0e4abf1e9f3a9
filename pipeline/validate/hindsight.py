"""The hindsight bound: the best any policy could have done on a held-out trip.

Every held-out trip is driven twice more, from the same scene as its strategies (the same
trajectory and walkers, :mod:`pipeline.validate.replay`): all electric (``all_ev``: x = 1 on
every segment, no guard) and all petrol (``all_petrol``: x = 0). Per traversal s of the true route (in driving order, a segment driven
twice is two traversals) the pair gives

* the realised EV energy e_s (kWh, all-electric run) and petrol-mode energy e_s^P (≈ 0),
* the petrol exhaust (NOx mg) and the exposure it causes, w_s = NOx_s · d_s (the planner's model
  of the pavement, the report's headline column ``exposure_nox_density``); electric-mode
  exposure w_s^E (0 for NOx).

The bound is the continuous knapsack on the true route with those realised figures, per
**piece**: every traversal is cut into :data:`PIECES` equal-length pieces (by the distance
driven into it, from the runs' per-second steps), so the bound may put the electric metres where
in a segment they avoid the most (the head after a junction holds the acceleration and most of
the NOx) — a policy that drives a share x of a segment as its head is one of its choices:

    max Σ x_s (w_s − w_s^E)   s.t.   Σ e_s^P + Σ x_s (e_s − e_s^P) ≤ B,   0 ≤ x_s ≤ 1,

solved exactly by Dantzig's greedy (:func:`pipeline.plan.knapsack.solve_knapsack`; traversals
that give energy back are taken whole first, they add budget). Its row in ``validation``
(strategy ``hindsight``) is the **computed optimum**: each piece's figures are the x-weighted mix
of its all-electric and all-petrol figures, summed per traversal (x per traversal = the
electric share of its length) — the ceiling of every policy in the linear model that a share x
of a piece avoids a share x of its exhaust and costs a share x of its energy. Every run of a
trip drives the same trajectory (:mod:`pipeline.validate.replay`), so the bound is also
*replayed* (strategy ``hindsight_replay``) exactly as solved: step by step, a step electric when
the bound's electric pieces cover at least half of the distance it drives
(:func:`step_schedule`, budget kept). What separates the two rows is then only that rounding of
pieces to whole steps and the first step (petrol, before the controller runs) — the execution
of the plan — while a policy driving a share x of each segment as its head, switched one step
early, loses more (the ``execution`` part of :mod:`pipeline.validate.breakdown`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from pipeline.plan.knapsack import solve_knapsack
from pipeline.validate.metrics import run_summary, segment_table
from pipeline.validate.replay import Run
from pipeline.validate.pieces import base_segment

#: The bound's row, and the three runs per trip it needs (driven in this order).
BOUND = "hindsight"
EV_RUN, PETROL_RUN, REPLAY_RUN = "all_ev", "all_petrol", "hindsight_replay"
RUNS = (EV_RUN, PETROL_RUN, REPLAY_RUN)
LABELS = {BOUND: "Hindsight bound (true route, realised energy and exhaust)",
          REPLAY_RUN: "Hindsight per-segment x, replayed", EV_RUN: "All electric", PETROL_RUN: "All petrol"}

#: Each traversal is cut into this many equal-length pieces for the bound (see the module doc).
PIECES = 10

#: Columns mixed by x between the all-petrol and the all-electric traversal.
MIXED = ("length_m", "elec_kwh", "co2_mg", "nox_mg", "pmx_mg", "exposure_nox_density", "exposure_nox_sumo",
         "persons_sumo")


@dataclass
class Bound:
    """The solved bound of one trip: traversals (aligned), x per traversal, energy and exposure."""

    trip_id: str
    trav: pd.DataFrame
    x: np.ndarray
    energy_kwh: float
    exposure: float
    avoided: float

    def x_of(self, segment: str, occurrence: int) -> float:
        """x of the ``occurrence``-th traversal (0-based) of ``segment``."""
        m = (self.trav["segment_id"].to_numpy() == segment) & (self.trav["occ"].to_numpy() == occurrence)
        if not m.any():
            m = self.trav["segment_id"].to_numpy() == segment
        return float(self.x[np.flatnonzero(m)[0]]) if m.any() else 0.0


#: What :func:`pieces` accumulates per piece (besides the metres): step column or product.
PIECE_SUMS = ("elec_kwh", "nox_mg", "seconds", "exposure_nox_sumo", "person_s")


def _traversals(steps: pd.DataFrame) -> tuple[pd.DataFrame, np.ndarray, np.ndarray]:
    """Steps on a segment (column ``seg``), each one's traversal number (a change of segment
    starts the next, as :func:`pipeline.validate.metrics.segment_table` counts them) and the
    row bounds of the traversals (``bounds[i]:bounds[i+1]``)."""
    st = steps.assign(seg=[base_segment(x) for x in steps["segment_id"]])
    st = st[st["seg"].notna()]
    trav = ((st["seg"] != st["seg"].shift()).cumsum() - 1).to_numpy()
    bounds = np.flatnonzero(np.diff(trav, prepend=-1, append=trav[-1] + 1)) if len(trav) else np.zeros(1, int)
    return st, trav, bounds


def pieces(run, density_of, k: int = PIECES) -> pd.DataFrame:
    """A run's steps cut into ``k`` equal-length pieces per traversal: segment_id, seq
    (traversal number, as in :func:`pipeline.validate.metrics.segment_table`), piece, length_m,
    elec_kwh, nox_mg, seconds, exposure_nox_sumo (NOx × walkers on the car's edge, per step),
    person_s (walkers × seconds), exposure_nox_density (NOx × d_s of the trip's hour). Each
    quantity is accumulated along the distance driven into the traversal and read at the
    fractions 0, 1/k, …, 1 (linear between steps), so every traversal has all ``k`` pieces
    whatever its number of steps, and they add up to its totals."""
    cols = ["segment_id", "seq", "piece", "length_m", *PIECE_SUMS, "exposure_nox_density"]
    if run.steps is None or run.steps.empty:
        return pd.DataFrame(columns=cols)
    st, trav, bounds = _traversals(run.steps)
    seg = st["seg"].to_numpy()
    d = st["speed_ms"].to_numpy(float)
    nox = st["nox_mg"].to_numpy(float)
    met = st["persons_present"].to_numpy(float) if "persons_present" in st else np.zeros(len(st))
    q = np.column_stack([d, st["elec_wh"].to_numpy(float) / 1000.0, nox, np.ones(len(st)), nox * met, met])
    nq = q.shape[1]
    frac = np.linspace(0.0, 1.0, k + 1)
    out = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        cd = np.concatenate([[0.0], np.cumsum(d[a:b])])
        cq = np.vstack([np.zeros(nq), np.cumsum(q[a:b], axis=0)])
        if cd[-1] <= 0:  # standing still the whole traversal: all of it in the head piece
            at = np.vstack([np.zeros(nq), np.repeat(cq[-1:], k, axis=0)])
        else:
            f = cd / cd[-1]
            at = np.column_stack([np.interp(frac, f, cq[:, j]) for j in range(nq)])
            # Ends pinned: what is done standing at the traversal's start (a wait inside the
            # junction before it, booked to its start) is the head's, never lost between pieces.
            at[0], at[-1] = 0.0, cq[-1]
        dq = np.diff(at, axis=0)
        out.append(pd.DataFrame({"segment_id": seg[a], "seq": int(trav[a]), "piece": np.arange(k),
                                 "length_m": dq[:, 0], **{c: dq[:, j + 1] for j, c in enumerate(PIECE_SUMS)}}))
    df = pd.concat(out, ignore_index=True)
    df["exposure_nox_density"] = df["nox_mg"] * np.array([density_of(x, run.hour) for x in df["segment_id"]])
    return df[cols]


def _with_occ(df: pd.DataFrame) -> pd.DataFrame:
    """Pieces with ``occ``: how many earlier traversals (``seq``) of the same segment."""
    first = df.drop_duplicates("seq")[["seq", "segment_id"]]
    first = first.assign(occ=first.groupby("segment_id").cumcount())
    return df.merge(first[["seq", "occ"]], on="seq")


def piece_rows(runs: list, density_of) -> pd.DataFrame:
    """The ``validation_pieces`` rows (without vehicle_id): :func:`pieces` of every finished
    all-electric and all-petrol run, with ``occ`` (earlier traversals of the same segment)."""
    frames = []
    for r in runs:
        if r.strategy not in (EV_RUN, PETROL_RUN) or r.error:
            continue
        p = pieces(r, density_of)
        if len(p):
            frames.append(_with_occ(p).assign(trip_id=r.trip_id, strategy=r.strategy))
    cols = ["trip_id", "strategy", "seq", "piece", "segment_id", "occ", "length_m", *PIECE_SUMS,
            "exposure_nox_density"]
    return pd.concat(frames, ignore_index=True)[cols] if frames else pd.DataFrame(columns=cols)


def align_pieces(ev: pd.DataFrame, petrol: pd.DataFrame) -> pd.DataFrame:
    """Pieces (:func:`pieces`) of the all-electric and all-petrol runs matched by (segment,
    occurrence, piece): the same stretch of road in both; columns ``<c>_e`` / ``<c>_p``."""
    cols = ["length_m", "elec_kwh", "nox_mg", "exposure_nox_density"]
    m = _with_occ(petrol).merge(_with_occ(ev)[["segment_id", "occ", "piece", *cols]],
                                on=["segment_id", "occ", "piece"], suffixes=("_p", "_e"))
    return m.sort_values(["seq", "piece"]).reset_index(drop=True)


def align(ev: pd.DataFrame, petrol: pd.DataFrame) -> pd.DataFrame:
    """Traversals of the same trip driven all electric and all petrol, matched by (segment,
    occurrence): the two runs drive the same route, but a segment the SUMO route passes twice
    is two traversals; one seen in only one of the runs (a teleport) is left out."""
    def occ(df):
        df = df.reset_index(drop=True).copy()
        df["occ"] = df.groupby("segment_id").cumcount()
        return df

    e, p = occ(ev), occ(petrol)
    keep = ["segment_id", "occ", "seq", *MIXED, "density"]
    m = p[keep].merge(e[["segment_id", "occ", *MIXED]], on=["segment_id", "occ"], suffixes=("_p", "_e"))
    return m.sort_values("seq").reset_index(drop=True)


def knapsack_x(cost: np.ndarray, gain: np.ndarray, room: float) -> np.ndarray:
    """Exact ``argmax Σ x·gain  s.t.  Σ x·cost ≤ room, 0 ≤ x ≤ 1`` (costs and gains of any sign).

    Energy-returning items (cost < 0) are taken whole first: they add room. One that also
    loses (gain < 0) becomes, with y = 1 − x, an ordinary item of cost −cost and gain −gain
    competing with the rest (the standard knapsack reduction); cost ≥ 0 with gain ≤ 0 is never
    worth it, cost = 0 with gain > 0 always. The rest is Dantzig's greedy on gain per kWh
    (:func:`pipeline.plan.knapsack.solve_knapsack`).
    """
    cost, gain = np.asarray(cost, float), np.asarray(gain, float)
    neg = cost < 0
    x = np.where(neg, 1.0, 0.0)
    room = room - float(cost[neg].sum())
    c_item = np.where(neg, -cost, cost)
    g_item = np.where(neg, -gain, gain)
    item = (c_item > 0) & (g_item > 0)
    x[(cost == 0) & (gain > 0)] = 1.0
    if item.any() and room > 0:
        take = np.clip(solve_knapsack(c_item[item], g_item[item] / c_item[item], room).x, 0.0, 1.0)
        idx = np.flatnonzero(item)
        x[idx] = np.where(neg[idx], 1.0 - take, take)
    return x


def solve(trip_id: str, trav: pd.DataFrame, budget_kwh: float, column: str = "exposure_nox_density") -> Bound:
    """The exact bound on aligned traversals (:func:`align`) for ``budget_kwh``.

    Parameters
    ----------
    column : str
        The exposure column maximised (``exposure_nox_density`` or ``exposure_nox_sumo``).
    """
    base_e = float(trav["elec_kwh_p"].sum())
    cost = (trav["elec_kwh_e"] - trav["elec_kwh_p"]).to_numpy(float)
    gain = (trav[f"{column}_p"] - trav[f"{column}_e"]).to_numpy(float)
    x = knapsack_x(cost, gain, budget_kwh - base_e)
    energy = base_e + float(cost @ x)
    total = float(trav[f"{column}_p"].sum())
    avoided = float(gain @ x)
    return Bound(trip_id, trav, x, energy, total - avoided, avoided)


def bound_segments(b: Bound) -> pd.DataFrame:
    """The bound as ``validation_segments`` rows: each traversal's figures mixed by its x."""
    t = b.trav
    x = b.x
    out = pd.DataFrame({"seq": t["seq"].to_numpy(), "segment_id": t["segment_id"].to_numpy()})
    for c in MIXED:
        out[c] = (1.0 - x) * t[f"{c}_p"].to_numpy(float) + x * t[f"{c}_e"].to_numpy(float)
    out["ev_m"] = x * t["length_m_e"].to_numpy(float)
    out["ev_s"] = np.nan
    out["t_enter"] = np.nan
    out["t_exit"] = np.nan
    out["x"] = x
    out["density"] = t["density"].to_numpy(float)
    out["energy_used_kwh"] = out["elec_kwh"].cumsum()
    return out


EXACT = ("elec_kwh", "nox_mg", "exposure_nox_density")


def piece_bound(trip_id: str, ev_run, pe_run, seg_e: pd.DataFrame, seg_p: pd.DataFrame, density_of,
                budget_kwh: float) -> tuple[Bound, pd.DataFrame, pd.DataFrame]:
    """The bound solved on pieces (:data:`PIECES` per traversal), reported per traversal.

    Returns
    -------
    (Bound, DataFrame, DataFrame)
        The bound per traversal (x = the electric share of its length; energy and exposure the
        pieces' exact sums), its ``validation_segments`` rows, and the aligned pieces
        (:func:`align_pieces`) with their x.
    """
    trav = align(seg_e, seg_p)
    pc = align_pieces(pieces(ev_run, density_of), pieces(pe_run, density_of))
    if not len(pc) or not len(trav):
        b = solve(trip_id, trav, budget_kwh)
        return b, bound_segments(b), pc.assign(x=0.0)
    bp = solve(trip_id, pc, budget_kwh)
    pc = pc.assign(x=bp.x, w=bp.x * pc["length_m_e"])
    for c in EXACT:
        pc[c] = (1.0 - bp.x) * pc[f"{c}_p"] + bp.x * pc[f"{c}_e"]
    agg = pc.groupby(["segment_id", "occ"]).agg(w=("w", "sum"), L=("length_m_e", "sum"), x_max=("x", "max"),
                                                **{c: (c, "sum") for c in EXACT})
    agg["x"] = np.where(agg["L"] > 0, agg["w"] / agg["L"].where(agg["L"] > 0, 1.0), agg["x_max"])
    key = pd.MultiIndex.from_arrays([trav["segment_id"], trav["occ"]])
    x = agg["x"].reindex(key).fillna(0.0).to_numpy()
    b = Bound(trip_id, trav, x, bp.energy_kwh, bp.exposure, bp.avoided)
    seg = bound_segments(b)
    for c in EXACT:  # the pieces' exact sums where a traversal has pieces
        exact = agg[c].reindex(key).to_numpy()
        seg[c] = np.where(np.isfinite(exact), exact, seg[c].to_numpy())
    seg["energy_used_kwh"] = seg["elec_kwh"].cumsum()
    return b, seg, pc


def step_schedule(ev_run, pc: pd.DataFrame, budget_kwh: float, k: int = PIECES) -> set[float]:
    """The steps (run clock ``t``) to drive electric so that a replay of the same trajectory
    executes the piece bound: a step is electric when the bound's x covers at least half of the
    distance it drives (a standing step: the x of the piece it stands in); if the all-electric
    run's energy of those steps passes the budget, the least covered partial steps go petrol.

    Parameters
    ----------
    ev_run : Run
        The trip's all-electric run (every run of a trip drives its trajectory).
    pc : DataFrame
        Aligned pieces with ``x`` (:func:`piece_bound`).
    """
    st, trav, bounds = _traversals(ev_run.steps)
    if not len(st):
        return set()
    x_of = {(s, int(o), int(j)): float(x) for s, o, j, x in pc[["segment_id", "occ", "piece", "x"]].itertuples(False)}
    seg, d = st["seg"].to_numpy(), st["speed_ms"].to_numpy(float)
    share = np.zeros(len(st))
    seen: dict[str, int] = {}
    for a, b in zip(bounds[:-1], bounds[1:]):
        occ = seen.get(seg[a], 0)
        seen[seg[a]] = occ + 1
        xs = np.array([x_of.get((seg[a], occ, j), 0.0) for j in range(k)])
        cd = np.concatenate([[0.0], np.cumsum(d[a:b])])
        if cd[-1] <= 0:
            share[a:b] = xs[0]
            continue
        edge = np.linspace(0.0, cd[-1], k + 1)
        c0, c1 = cd[:-1, None], cd[1:, None]
        cover = np.clip(np.minimum(c1, edge[None, 1:]) - np.maximum(c0, edge[None, :-1]), 0.0, None) @ xs
        stand = xs[np.minimum((cd[:-1] / cd[-1] * k).astype(int), k - 1)]
        share[a:b] = np.where(cd[1:] > cd[:-1], cover / np.maximum(cd[1:] - cd[:-1], 1e-12), stand)
    ev = share >= 0.5
    e = st["elec_wh"].to_numpy(float) / 1000.0
    for i in np.argsort(np.where(ev & (share < 1.0), share, np.inf)):  # least covered partial steps first
        if e[ev].sum() <= budget_kwh or not (ev[i] and share[i] < 1.0):
            break
        ev[i] = False
    return {round(float(t), 3) for t in st["t"].to_numpy()[ev]}


class HindsightRuns:
    """The bound's runs during a replay: what the three runs decide, and the bound solved as
    soon as a trip's all-electric and all-petrol runs are done (its ``hindsight_replay`` run
    comes after them in the same trip and drives the bound's pieces step by step,
    :func:`step_schedule`: the replay drives every run of a trip on the same trajectory)."""

    def __init__(self, budget_kwh: float, density_of):
        self.budget_kwh = budget_kwh
        self.density_of = density_of
        self.runs: dict[tuple[str, str], object] = {}
        self.bounds: dict[str, Bound] = {}
        self.steps: dict[str, set[float]] = {}

    def decide(self, name: str, trip, seg: str, prefix: list[str]) -> float:
        if name == EV_RUN:
            return 1.0
        if name == PETROL_RUN:
            return 0.0
        b = self.bounds.get(trip.trip_id)
        return 0.0 if b is None else b.x_of(seg, max(prefix.count(seg) - 1, 0))

    def schedule(self, name: str, trip) -> set[float] | None:
        """The electric steps of the bound's replay (None for every other run)."""
        return self.steps.get(trip.trip_id, set()) if name == REPLAY_RUN else None

    def on_run(self, run) -> None:
        if run.strategy not in (EV_RUN, PETROL_RUN):
            return
        self.runs[(run.trip_id, run.strategy)] = run
        ev, pe = self.runs.get((run.trip_id, EV_RUN)), self.runs.get((run.trip_id, PETROL_RUN))
        if ev is not None and pe is not None and ev.error is None and pe.error is None:
            empty = pd.DataFrame(columns=["sumo_edge_id", "minute", "persons_present"])
            seg_e, seg_p = segment_table(ev, self.density_of, empty), segment_table(pe, self.density_of, empty)
            if len(seg_e) and len(seg_p):
                b, _, pc = piece_bound(run.trip_id, ev, pe, seg_e, seg_p, self.density_of, self.budget_kwh)
                self.bounds[run.trip_id] = b
                self.steps[run.trip_id] = step_schedule(ev, pc, self.budget_kwh)


def bound_rows(runs: list, segs: list[pd.DataFrame], budget_kwh: float,
               density_of) -> tuple[list[dict], list[pd.DataFrame]]:
    """The ``hindsight`` rows (one per trip whose two extreme runs finished) from the final
    segment tables (with SUMO's walker counts): ``(validation rows, validation_segments frames)``."""
    by = {(r.trip_id, r.strategy): (r, s) for r, s in zip(runs, segs)}
    rows, frames = [], []
    for (tid, name), (ev, seg_e) in by.items():
        if name != EV_RUN or (tid, PETROL_RUN) not in by:
            continue
        pe, seg_p = by[(tid, PETROL_RUN)]
        if ev.error or pe.error or not len(seg_e) or not len(seg_p):
            continue
        _, seg, _ = piece_bound(tid, ev, pe, seg_e, seg_p, density_of, budget_kwh)
        seg.insert(0, "strategy", BOUND)
        seg.insert(0, "trip_id", tid)
        run = Run(tid, BOUND, ev.hour, pd.DataFrame(), [], ev.arrived and pe.arrived, ev.teleported or pe.teleported,
                  0.0, pe.sim_s, pe.walkers)
        rows.append(run_summary(run, seg, budget_kwh))
        frames.append(seg)
    return rows, frames
