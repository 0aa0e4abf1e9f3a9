"""Problems 1–3 of the paper as HiGHS linear programmes, built once and re-solved.

A model is built sparse once per origin (its columns are the segments reachable on the
routes through the origin); across budgets only the row bounds change, across hours only the
objective coefficients, so HiGHS warm-starts from the previous basis.

- :class:`KnapsackLP` — Problems 1 and 3: one row ``Σ p_s ē_s x_s <= E``.
- :class:`RobustLP` — Problem 2: one row per route, ``Σ_{s in R} ē_s x_s <= E``; it also
  traces the exact piecewise-linear ``x_i(E)`` of a column by parametric right-hand-side
  analysis (:meth:`RobustLP.breakpoints`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

_BANNER_DONE = False


def new_highs():
    """A quiet ``highspy.Highs`` (the first construction prints a banner to fd 1: hide it,
    or it would corrupt ``--json`` output)."""
    global _BANNER_DONE
    # highspy: only LP solves need it
    import highspy

    if not _BANNER_DONE:
        fd = os.dup(1)
        null = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(null, 1)
            h = highspy.Highs()
        finally:
            os.dup2(fd, 1)
            os.close(fd)
            os.close(null)
        _BANNER_DONE = True
    else:
        h = highspy.Highs()
    h.setOptionValue("output_flag", False)
    h.setOptionValue("primal_feasibility_tolerance", 1e-10)
    h.setOptionValue("dual_feasibility_tolerance", 1e-10)
    h.changeObjectiveSense(highspy.ObjSense.kMaximize)
    return h


class SparseLP:
    """``max c·x  s.t.  rows (CSR) <= ub or >= lb, lo <= x <= hi`` in HiGHS, re-solvable."""

    def __init__(self, cost: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 rows: Sequence[tuple[np.ndarray, np.ndarray]], row_lo: np.ndarray, row_hi: np.ndarray):
        # highspy: only LP solves need it
        import highspy

        self._hs = highspy
        self.h = new_highs()
        n = len(cost)
        self.n = n
        self.lo, self.hi = np.asarray(lo, float), np.asarray(hi, float)
        self.h.addVars(n, self.lo, self.hi)
        if n:
            self.h.changeColsCost(n, np.arange(n, dtype=np.int32), np.asarray(cost, float))
        self.m = len(rows)
        if rows:
            starts = np.cumsum([0] + [len(ix) for ix, _ in rows[:-1]]).astype(np.int32)
            idx = np.concatenate([np.asarray(ix, np.int32) for ix, _ in rows])
            val = np.concatenate([np.asarray(v, float) for _, v in rows])
            self.h.addRows(self.m, np.asarray(row_lo, float), np.asarray(row_hi, float),
                           len(idx), starts, idx, val)
        self.rows = rows

    def set_cost(self, cost: np.ndarray) -> None:
        self.h.changeColsCost(self.n, np.arange(self.n, dtype=np.int32), np.asarray(cost, float))

    def set_row_upper(self, rows: np.ndarray, upper: float) -> None:
        k = len(rows)
        inf = self._hs.kHighsInf
        self.h.changeRowsBounds(k, np.asarray(rows, np.int32), np.full(k, -inf), np.full(k, float(upper)))

    def set_col_bounds(self, cols: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        self.lo[cols], self.hi[cols] = lo, hi
        self.h.changeColsBounds(len(cols), np.asarray(cols, np.int32), np.asarray(lo, float), np.asarray(hi, float))

    def solve(self) -> tuple[str, np.ndarray, float]:
        """Run HiGHS; returns (``optimal``|``infeasible``, x, objective)."""
        self.h.run()
        st = self.h.getModelStatus()
        ms = self._hs.HighsModelStatus
        if st == ms.kOptimal:
            x = np.asarray(self.h.getSolution().col_value, float) if self.n else np.zeros(0)
            x = np.clip(x, self.lo, self.hi)  # HiGHS may overshoot a bound by its tolerance
            return "optimal", x, float(self.h.getInfo().objective_function_value)
        if st in (ms.kInfeasible, ms.kUnboundedOrInfeasible):
            return "infeasible", np.zeros(self.n), float("nan")
        raise RuntimeError(f"HiGHS ended with status {self.h.modelStatusToString(st)}")


class KnapsackLP:
    """Problem 1 (``ratio = d``) or 3 (``ratio = d·f``) for one origin.

    Parameters
    ----------
    cost : ndarray
        ``p_s ē_s`` per column.
    ratio : ndarray
        Objective weight per unit of cost.
    forced : ndarray of bool, optional
        Green zones (x = 1).
    """

    def __init__(self, cost: np.ndarray, ratio: np.ndarray, forced: np.ndarray | None = None):
        self.cost = np.asarray(cost, float)
        n = len(self.cost)
        lo = np.zeros(n) if forced is None else np.asarray(forced, float)
        nz = np.flatnonzero(self.cost)
        self.lp = SparseLP(self.cost * ratio, lo, np.ones(n), [(nz, self.cost[nz])], np.array([-np.inf]), np.array([0.0]))

    def set_ratio(self, ratio: np.ndarray) -> None:
        self.lp.set_cost(self.cost * np.asarray(ratio, float))

    def solve(self, budget: float) -> tuple[str, np.ndarray, float]:
        """Re-solve at budget E: only the row bound changes."""
        self.lp.set_row_upper(np.array([0]), budget)
        return self.lp.solve()


class RobustLP:
    """Problem 2 for one origin: ``Σ_{s in R} ē_s x_s <= E`` for every route R.

    Parameters
    ----------
    energy : ndarray
        ``ē_s`` per column.
    route_cols : list of ndarray
        Column indices of each route's remaining part (origin onwards).
    value : ndarray
        Objective coefficient per column (``p_s d_s ē_s``).
    forced : ndarray of bool, optional
        Green zones (x = 1).
    """

    def __init__(self, energy: np.ndarray, route_cols: Sequence[np.ndarray], value: np.ndarray,
                 forced: np.ndarray | None = None):
        self.energy = np.asarray(energy, float)
        n = len(self.energy)
        self.route_cols = [np.unique(np.asarray(c, np.int64)) for c in route_cols]
        rows = [(c, self.energy[c]) for c in self.route_cols]
        m = len(rows)
        self.A = np.zeros((m, n))
        for r, c in enumerate(self.route_cols):
            self.A[r, c] = self.energy[c]
        lo = np.zeros(n) if forced is None else np.asarray(forced, float)
        self.lp = SparseLP(value, lo, np.ones(n), rows, np.full(m, -np.inf), np.zeros(m))
        self.all_rows = np.arange(m)
        self.route_energy = self.A.sum(axis=1)

    def set_value(self, value: np.ndarray) -> None:
        self.lp.set_cost(value)

    def solve(self, budget: float) -> tuple[str, np.ndarray, float]:
        """Re-solve at budget E: only the row bounds change."""
        self.lp.set_row_upper(self.all_rows, budget)
        return self.lp.solve()

    def _interval(self, budget: float, x: np.ndarray) -> tuple[np.ndarray, float, float]:
        """dx/dE of the current optimal basis and how far E may move down/up keeping it.

        With the basis fixed, the nonbasic columns stay at their bounds and the nonbasic
        (tight) rows keep activity = E, so the basic columns solve ``A[N_r, B] dx_B = 1``.
        The basis stays primal feasible (hence optimal: dual feasibility does not depend on
        E) until a basic column reaches 0 or 1 or a basic row reaches E.
        """
        _, bv = self.lp.h.getBasicVariables()  # col j -> j, row r -> -(r + 1)
        bv = np.asarray(bv, dtype=np.int64)
        bcols = bv[bv >= 0]
        brows = -bv[bv < 0] - 1
        nrows = np.setdiff1d(self.all_rows, brows)
        dx = np.zeros(len(x))
        if len(bcols):
            M = self.A[np.ix_(nrows, bcols)]
            dx[bcols] = np.linalg.solve(M, np.ones(len(nrows)))
        act = self.A @ x
        dact = self.A @ dx
        bounds = {}
        # derivatives below this are round-off of a zero (rows sharing a column pattern)
        zero = 1e-11 * max(1.0, float(np.abs(dx).max()) if len(dx) else 1.0)
        for sign in (+1.0, -1.0):
            t = np.inf
            d = sign * dx
            up = d > zero
            dn = d < -zero
            if up.any():
                t = min(t, float(np.min((1.0 - x[up]) / d[up])))
            if dn.any():
                t = min(t, float(np.min(x[dn] / -d[dn])))
            # basic rows: slack (E + s t) - (act + s t dact) must stay >= 0
            if len(brows):
                g = sign * (dact[brows] - 1.0)
                k = g > zero
                if k.any():
                    slack = np.maximum(budget - act[brows][k], 0.0)
                    t = min(t, float(np.min(slack / g[k])))
            bounds[sign] = max(t, 0.0)
        return dx, bounds[-1.0], bounds[1.0]

    def feasible_from(self, forced: np.ndarray | None) -> float:
        """The least budget for which the green zones fit on every route (0 without them)."""
        if forced is None or not np.any(forced):
            return 0.0
        return float((self.A[:, np.asarray(forced, bool)]).sum(axis=1).max())

    def _line(self, col: int, budget: float) -> tuple[float, float, float, float, float]:
        """Solve at E; return (E, x_col, dx_col/dE, lo, hi) with [lo, hi] where that basis holds."""
        status, x, _ = self.solve(budget)
        if status != "optimal":
            raise RuntimeError(f"Problem 2 infeasible at budget {budget} >= its feasibility threshold")
        dx, t_dn, t_up = self._interval(budget, x)
        return (budget, float(x[col]), float(dx[col]), budget - t_dn, budget + t_up)

    def breakpoints(self, col: int, e_max: float | None = None, start: float = 0.0,
                    tol: float = 1e-12, max_solves: int = 5000) -> list[tuple[float, float]]:
        """Exact breakpoints ``[(E, x_col(E)), ...]`` of Problem 2's optimum on [start, e_max].

        Each solve gives the optimal basis at E, on whose interval [lo, hi] x is affine in E
        (parametric right-hand side), hence a line for x_col. Between two solved budgets the
        gap is closed by solving where their lines meet (the breakpoint when there is one)
        and recursing; two bases that touch (``hi >= lo``) leave no gap. Equal lines across a
        gap are checked once more at its middle before the gap is taken as linear. Beyond
        ``e_max`` (default: the most energy-hungry route) every x is 1.
        """
        if e_max is None:
            e_max = float(self.route_energy.max()) if len(self.route_energy) else 0.0
        e_max = max(e_max, start)
        min_w = 1e-9 * max(e_max - start, 1e-12)
        budget = [max_solves]
        pts: list[tuple[float, float]] = []

        def line(E):
            budget[0] -= 1
            L = self._line(col, E)
            pts.append((L[0], min(max(L[1], 0.0), 1.0)))
            return L

        def at(L, e):
            return min(max(L[1] + L[2] * (e - L[0]), 0.0), 1.0)

        def close(L, R):
            stack = [(L, R)]
            while stack:
                L, R = stack.pop()
                a, b = max(L[4], L[0]), min(R[3], R[0])
                if a >= b - tol or R[0] - L[0] <= min_w or budget[0] <= 0:
                    j = min(max(a, L[0]), R[0])
                    pts.append((j, at(L, j)))
                    k = min(max(b, L[0]), R[0])
                    pts.append((k, at(R, k)))
                    continue
                same = abs(L[2] - R[2]) <= 1e-9 * max(1.0, abs(L[2])) and abs(at(L, R[0]) - R[1]) <= 1e-10
                if same:
                    M = line((a + b) / 2)
                    if abs(M[1] - at(L, M[0])) <= 1e-10 and abs(M[2] - L[2]) <= 1e-9 * max(1.0, abs(L[2])):
                        continue
                else:
                    e = (a + b) / 2
                    if L[2] != R[2]:
                        e_star = (R[1] - L[1] + L[2] * L[0] - R[2] * R[0]) / (L[2] - R[2])
                        if a < e_star < b:
                            e = e_star
                    M = line(e)
                stack.append((M, R))
                stack.append((L, M))

        L0 = line(start)
        if e_max > start:
            close(L0, line(e_max))
        return simplify(pts, tol)


class RobustThreshold:
    """Problem 2's schedule on an origin i in closed form: ``x_i(E) = clamp((E − a)/ē_i, 0, 1)``.

    The origin lies on every route ahead, so with ``y_s = ē_s x_s`` it enters every route row
    with coefficient 1. Let F(B) be the optimum of the other segments when every route leaves
    them budget B (concave, piecewise linear). Problem 2 is ``max_{y_i in [0, ē_i]} d_i y_i +
    F(E − y_i)``; its optimum gives the rest the budget ``a`` where F's slope falls to d_i and
    the origin the remainder: ``y_i = clamp(E − a, 0, ē_i)``. ``a = argmax_B F(B) − d_i B`` is
    one LP — the rest's columns plus a column B, rows ``Σ_{s in R, s != i} ē_s x_s − B <= 0``,
    objective ``Σ p_s d_s ē_s x_s − d_i B`` — built once per origin; hours change its costs.
    (:meth:`RobustLP.breakpoints` traces the same function independently; the tests compare.)
    """

    def __init__(self, energy: np.ndarray, route_cols: Sequence[np.ndarray], col: int):
        e = np.asarray(energy, float)
        n = len(e)
        self.rest = np.array([k for k in range(n) if k != col], dtype=np.int64)
        pos = {int(k): j for j, k in enumerate(self.rest)}
        b = len(self.rest)  # the column B
        rows = []
        top = 0.0
        for c in route_cols:
            cols = [pos[int(k)] for k in c if int(k) != col]
            rows.append((np.array(cols + [b], dtype=np.int64), np.concatenate([e[self.rest[cols]], [-1.0]])))
            top = max(top, float(e[self.rest[cols]].sum()))
        self.col, self.e_i, self.e_rest = col, float(e[col]), e[self.rest]
        # beyond `top` the rest is saturated (F flat): B never needs more
        self.lp = SparseLP(np.zeros(b + 1), np.zeros(b + 1), np.concatenate([np.ones(b), [top]]), rows,
                           np.full(len(rows), -np.inf), np.zeros(len(rows)))

    def threshold(self, value: np.ndarray, d_i: float) -> float:
        """``a`` for objective coefficients ``value`` (p_s d_s ē_s per column) and origin density d_i.

        When F's slope equals d_i over an interval (ties, e.g. segments without density) every
        ``a`` in it is optimal; a relative 1e-9 on B's cost picks the smallest, i.e. the origin
        goes first among equals (it is driven now; the plan ahead may still change).
        """
        value = np.asarray(value, float)
        rest = value[self.rest]
        ratios = rest[self.e_rest > 0] / self.e_rest[self.e_rest > 0]  # p_s d_s: value per kWh
        scale = max(float(d_i), float(ratios.max()) if len(ratios) else 0.0, 1.0)
        self.lp.set_cost(np.concatenate([rest, [-float(d_i) - 1e-9 * scale]]))
        status, x, _ = self.lp.solve()
        if status != "optimal":  # pragma: no cover - x = 0, B = 0 is always feasible
            raise RuntimeError("Problem 2 threshold LP not optimal")
        return float(x[-1])


def simplify(pts: list[tuple[float, float]], tol: float = 1e-12) -> list[tuple[float, float]]:
    """Sort points by E, drop duplicates and interior points collinear with their neighbours."""
    out: list[tuple[float, float]] = []
    for p in sorted(set(pts)):
        if out and abs(p[0] - out[-1][0]) <= tol and abs(p[1] - out[-1][1]) <= 1e-10:
            continue
        while len(out) >= 2:
            (e0, x0), (e1, x1) = out[-2], out[-1]
            if p[0] - e0 <= tol or abs(x0 + (p[1] - x0) * (e1 - e0) / (p[0] - e0) - x1) > 1e-10:
                break
            out.pop()
        out.append(p)
    return out


def interpolate(pts: Sequence[tuple[float, float]], budget: float) -> float:
    """x(E) from breakpoints (constant beyond the ends; 0 below a budget of 0)."""
    if budget < 0 or not pts:
        return 0.0
    if budget <= pts[0][0]:
        return pts[0][1]
    for (e0, x0), (e1, x1) in zip(pts, pts[1:]):
        if budget <= e1:
            return x1 if e1 - e0 <= 0 else x0 + (x1 - x0) * (budget - e0) / (e1 - e0)
    return pts[-1][1]
