"""Held-out evaluation of the two route models, split by time.

The newest trips are held out; both models are trained on the first n of the older trips
for growing n, and asked at positions along every held-out trip:

* next-segment top-1 accuracy: is the most likely next segment the one actually driven?
  (A model with no answer, or one that predicts the trip ends, is wrong.)
* Brier score and log-loss of p_s^i: at each checked position, every segment the model
  gives a probability and every segment the car really drives from there on is one binary
  forecast (outcome: driven before the trip ended).
* consistency: 0 <= p <= 1 everywhere and p = 1 on the current segment.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from pipeline.constructs.route import DrivenTrip
from pipeline.errors import KerbError
from pipeline.mine.markov import MarkovModel, count_transitions, storage_bytes
from pipeline.mine.predict import markov_model_predict, route_model_predict
from pipeline.mine.probability import END, RouteIndex
from pipeline.mine.routes import DEFAULT_CAPACITY, build_store, driven_trips

#: Probabilities are clipped to [EPS, 1 - EPS] for the log-loss.
EPS = 1e-4


def _top1(dist: dict) -> str | None:
    if not dist:
        return None
    return min(dist.items(), key=lambda kv: (-kv[1], kv[0]))[0]


def _ask(model_name: str, routes, markov: MarkovModel, seg: str, hist: list[str], with_p: bool):
    """(p_s or None, next-segment distribution) of one model; p_s only when asked (it costs more)."""
    if model_name == "routes":
        p, nxt, _ = route_model_predict(routes, seg, hist)
        return (p if with_p else None), nxt
    if with_p:
        return markov_model_predict(markov, seg, hist)
    return None, markov.next_distribution(hist) or {}


def _scores(p: dict, future: set[str]) -> tuple[float, float, int]:
    """Sum of squared errors, sum of log-losses and number of forecasts for one position."""
    se = ll = 0.0
    keys = set(p) | future
    for s in keys:
        y = 1.0 if s in future else 0.0
        q = float(p.get(s, 0.0))
        se += (q - y) ** 2
        q = min(1 - EPS, max(EPS, q))
        ll -= y * math.log(q) + (1 - y) * math.log(1 - q)
    return se, ll, len(keys)


def evaluate_models(trips: Sequence[DrivenTrip], train_sizes: Sequence[int] | None = None, test_share: float = 0.25,
                    capacity: int = DEFAULT_CAPACITY, order: int = 1, p_stride: int = 5) -> dict:
    """Evaluate the route store and the Markov model on the newest trips.

    Parameters
    ----------
    trips : sequence of DrivenTrip
        Oldest first (as :func:`pipeline.mine.routes.driven_trips` yields them).
    train_sizes : sequence of int, optional
        How many of the older trips each model is trained on; default a doubling series
        up to all of them.
    test_share : float
        Share of the newest trips held out.
    capacity, order : int
        Route store capacity and Markov order.
    p_stride : int
        p_s^i is scored at the first position of each held-out trip and every
        ``p_stride``-th after it (next-segment accuracy at every position).

    Returns
    -------
    dict
        ``test_trips``, ``rows`` (one per training size: trips_seen, top1_*, brier_*,
        logloss_*, routes_bytes, markov_bytes, n_routes, n_transitions), ``consistency``.
    """
    trips = [t for t in trips if len(t.segments) >= 2]
    n_test = max(1, int(round(len(trips) * test_share)))
    train, test = trips[:-n_test], trips[-n_test:]
    if not train:
        raise ValueError("need at least two trips of two or more segments to evaluate")
    if train_sizes is None:
        train_sizes, n = [], 1
        while n < len(train):
            train_sizes.append(n)
            n *= 2
        train_sizes.append(len(train))
    rows = []
    bad_range = origin_not_one = checked = 0
    for n in train_sizes:
        seen = train[: min(n, len(train))]
        store = build_store(seen, capacity)
        routes = RouteIndex(store.routes())
        model = MarkovModel(count_transitions((t.segments for t in seen), order), order)
        acc = {"routes": [0, 0], "markov": [0, 0]}
        err = {m: [0.0, 0.0, 0] for m in acc}
        for t in test:
            segs = t.segments
            for i in range(len(segs) - 1):
                hist = segs[: i + 1]
                score_p = i % p_stride == 0
                for m in acc:
                    p, nxt = _ask(m, routes, model, segs[i], hist, score_p)
                    guess = _top1(nxt)
                    acc[m][0] += guess == segs[i + 1] and guess != END
                    acc[m][1] += 1
                    if p is not None:
                        se, ll, k = _scores(p, set(segs[i:]))
                        e = err[m]
                        e[0] += se
                        e[1] += ll
                        e[2] += k
                        checked += 1
                        bad_range += sum(not (0.0 <= v <= 1.0) for v in p.values())
                        origin_not_one += bool(p) and p.get(segs[i]) != 1.0
        row = {"trips_seen": len(seen), "n_routes": len(routes), "n_transitions": len(model.counts),
               "routes_bytes": storage_bytes(routes=routes.routes), "markov_bytes": storage_bytes(transitions=model.rows())}
        for m in acc:
            row[f"top1_{m}"] = acc[m][0] / acc[m][1] if acc[m][1] else None
            row[f"brier_{m}"] = err[m][0] / err[m][2] if err[m][2] else None
            row[f"logloss_{m}"] = err[m][1] / err[m][2] if err[m][2] else None
        rows.append(row)
    return {"test_trips": len(test), "train_trips": len(train), "rows": rows,
            "consistency": {"p_sets_checked": checked, "p_out_of_range": bad_range, "origin_not_one": origin_not_one}}


def evaluate_vehicle(con, vehicle: str, capacity: int = DEFAULT_CAPACITY, order: int = 1,
                     test_share: float = 0.25) -> dict:
    """:func:`evaluate_models` on ``vehicle``'s matched trips (oldest first)."""
    trips = list(driven_trips(con, vehicle))
    try:
        return evaluate_models(trips, capacity=capacity, order=order, test_share=test_share)
    except ValueError as e:
        raise KerbError(f"vehicle {vehicle!r}: cannot evaluate: {e}") from None
