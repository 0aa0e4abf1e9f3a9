"""p_s^i for a vehicle on a segment, from its mined route store or Markov model.

Both models answer the same question: being on ``segment`` (after ``prefix`` this trip),
how likely is each segment to be driven before the trip ends. The route model is the
paper's formula (:mod:`pipeline.mine.probability`); the Markov model is the Appendix's
chain (:mod:`pipeline.mine.markov`).

When a prefix is given and no stored route was driven through all of it (a new
combination of familiar roads), the route model backs off to the longest tail of the
prefix that some route does contain, down to the current segment alone
(:meth:`RouteIndex.consistent`); the answer says which prefix was used.
"""

from __future__ import annotations

from collections.abc import Sequence

import duckdb

from pipeline.errors import KerbError
from pipeline.mine.markov import MarkovModel, load_markov
from pipeline.mine.probability import RouteIndex, consistent_routes, distributions
from pipeline.mine.routes import load_routes

MODELS = ("routes", "markov")


def route_model_predict(routes, origin: str, prefix: Sequence[str] | None = None) -> tuple[dict, dict, list | None]:
    """(p_s, next-segment distribution, prefix used) under the route model with prefix back-off.

    ``routes`` may be (route_id, segments, count) rows or a :class:`RouteIndex` (faster when
    asked many times).
    """
    idx = routes if isinstance(routes, RouteIndex) else RouteIndex(routes)
    kept, used = idx.consistent(origin, prefix, backoff=True)
    p, nxt = distributions(kept)
    return p, nxt, used


def markov_model_predict(model: MarkovModel, origin: str, prefix: Sequence[str] | None = None) -> tuple[dict, dict]:
    """(p_s, next-segment distribution) under the Markov model."""
    hist = list(prefix) if prefix else [origin]
    return model.visit_probabilities(origin, hist), dict(model.next_distribution(hist) or {})


def predict(con: duckdb.DuckDBPyConnection, vehicle: str, segment: str, prefix: Sequence[str] | None = None,
            model: str = "routes") -> dict:
    """Probabilities of every segment reachable from ``segment`` for ``vehicle``.

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    vehicle : str
    segment : str
        The segment the car is on (r_i).
    prefix : sequence of str, optional
        Segments driven so far this trip; the current segment is appended when missing.
    model : {'routes', 'markov'}

    Returns
    -------
    dict
        ``vehicle``, ``segment``, ``model``, ``prefix_used``, ``probabilities`` (segment ->
        p, highest first), ``next`` (next segment -> probability, ``''`` = trip ends),
        ``n_routes`` / ``n_transitions`` and ``message``.

    Raises
    ------
    KerbError
        Unknown model, or a vehicle with nothing mined.
    """
    if model not in MODELS:
        raise KerbError(f"--model: unknown model {model!r} (choose from {', '.join(MODELS)})")
    pre = [s for s in (prefix or []) if s]
    if pre and pre[-1] != segment:
        pre.append(segment)
    out: dict = {"vehicle": vehicle, "segment": segment, "model": model}
    if model == "routes":
        routes = load_routes(con, vehicle)
        if not routes:
            raise KerbError(f"vehicle {vehicle!r}: no routes mined (run `kerb mine --vehicle {vehicle}`)")
        p, nxt, used = route_model_predict(routes, segment, pre)
        out["n_routes"] = len(routes)
        out["n_routes_through_segment"] = len(consistent_routes(routes, segment, used))
    else:
        m = load_markov(con, vehicle)
        if not m.counts:
            raise KerbError(f"vehicle {vehicle!r}: no transitions mined (run `kerb mine --vehicle {vehicle}`)")
        p, nxt = markov_model_predict(m, segment, pre)
        used = pre[-m.order :] if len(pre) > 1 and m.order > 1 else None
        out["order"] = m.order
        out["n_transitions"] = len(m.counts)
    out["prefix_used"] = used
    out["probabilities"] = dict(sorted(((s, float(v)) for s, v in p.items()), key=lambda kv: (-kv[1], kv[0])))
    out["next"] = dict(sorted(nxt.items(), key=lambda kv: (-kv[1], kv[0])))
    out["message"] = (
        f"{len(p)} segments reachable" if p else f"segment {segment!r} is not on any mined route of vehicle {vehicle!r}"
    )
    return out
