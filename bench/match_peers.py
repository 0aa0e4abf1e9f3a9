"""Peers of the kerb matcher on exactly the same network and traces: fastmm and leuvenmapmatching.

Both get the kerb segments as their graph, in the same metric CRS: a node per distinct segment
end point (so parts of one OSM edge chain up), an edge per segment (fastmm) or per segment
vertex pair (leuvenmapmatching, which matches to straight edges). Their answers are mapped back
to segment indices, so one scorer serves all three.

Settings follow the peers' documentation: fastmm needs ``reverse_tolerance`` (~20 m) on 1 Hz
data or it loops around blocks; it precomputes an upper-bounded origin-destination table
(UBODT, ``delta`` metres), timed separately. leuvenmapmatching uses its DistanceMatcher with
an rtree index (else it scans the whole map for every fix).

:func:`side_by_side` runs all three on the same traces and scores them with one scorer.
"""

from __future__ import annotations

import os
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from pipeline.match.compact import MatchNetwork


def available() -> dict[str, str | None]:
    """Installed peer versions (None when missing)."""
    out: dict[str, str | None] = {}
    for name in ("fastmm", "leuvenmapmatching", "rtree"):
        try:
            from importlib.metadata import version

            __import__(name)
            out[name] = version(name)
        except Exception:  # not installed or broken: reported, never fatal
            out[name] = None
    return out


@contextmanager
def _quiet():
    """Silence C++ logging written straight to fds 1/2 (fastmm's spdlog progress lines)."""
    saved = [os.dup(1), os.dup(2)]
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, null):
            os.close(fd)


def _node_ids(net: MatchNetwork, pts: np.ndarray) -> np.ndarray:
    key = np.round(pts, 2)  # 1 cm in metres: shared junction points get one id
    _, inv = np.unique(key, axis=0, return_inverse=True)
    return inv.ravel().astype(np.int64)


class FastmmPeer:
    """fastmm (C++ FMM fork) on the kerb segments."""

    name = "fastmm"

    def __init__(self, net: MatchNetwork, delta_m: float = 3000.0):
        import fastmm

        self.fastmm = fastmm
        self.net = net
        starts = net.xy[net.geom_ptr[:-1]]
        ends = net.xy[net.geom_ptr[1:] - 1]
        ids = _node_ids(net, np.vstack([starts, ends]))
        src, dst = ids[: net.n], ids[net.n:]
        with _quiet():
            self.network = fastmm.Network()
            for i in range(net.n):
                g = net.xy[net.geom_ptr[i]:net.geom_ptr[i + 1]]
                self.network.add_edge(int(i), source=int(src[i]), target=int(dst[i]),
                                      geom=[(float(x), float(y)) for x, y in g])
            self.network.finalize()
            t0 = time.perf_counter()
            self.cache = tempfile.mkdtemp(prefix="fastmm-ubodt-")
            self.matcher = fastmm.FastMapMatch(self.network, fastmm.TransitionMode.SHORTEST,
                                               max_distance_between_candidates=delta_m, cache_dir=self.cache)
            self.precompute_s = time.perf_counter() - t0
        self.ubodt_mb = sum(f.stat().st_size for f in Path(self.cache).iterdir()) / 2**20
        self.delta_m = delta_m

    def match(self, x, y, t, sigma_m: float) -> list[int]:
        """Segment indices in driving order (pieces concatenated)."""
        traj = self.fastmm.Trajectory.from_xyt_tuples([(float(a), float(b), float(c)) for a, b, c in zip(x, y, t)])
        res = self.matcher.match(traj, max_candidates=8, candidate_search_radius=max(50.0, 4 * sigma_m),
                                 gps_error=sigma_m, reverse_tolerance=20.0)
        out: list[int] = []
        for sub in res.subtrajectories:
            if sub.error_code != self.fastmm.MatchErrorCode.SUCCESS:
                continue
            for seg in sub.segments:
                for e in seg.edges:
                    if not out or out[-1] != e.edge_id:
                        out.append(int(e.edge_id))
        return out


class LeuvenPeer:
    """leuvenmapmatching's DistanceMatcher on the kerb segments (vertex graph, rtree index)."""

    name = "leuvenmapmatching"

    def __init__(self, net: MatchNetwork):
        from leuvenmapmatching.map.inmem import InMemMap

        self.net = net
        t0 = time.perf_counter()
        ids = _node_ids(net, net.xy)
        self.map = InMemMap("kerb", use_latlon=False, use_rtree=True, index_edges=True)
        for nid, (x, y) in zip(ids, net.xy):
            self.map.add_node(int(nid), (float(y), float(x)))
        self.edge_seg: dict[tuple[int, int], int] = {}
        for i in range(net.n):
            a, b = net.geom_ptr[i], net.geom_ptr[i + 1]
            for u, v in zip(ids[a:b - 1], ids[a + 1:b]):
                if u != v:
                    self.map.add_edge(int(u), int(v))
                    self.edge_seg[(int(u), int(v))] = i
        self.map.purge()
        self.precompute_s = time.perf_counter() - t0

    def match(self, x, y, t, sigma_m: float) -> list[int]:
        """Segment indices in driving order (as far as the matcher got)."""
        from leuvenmapmatching.matcher.distance import DistanceMatcher

        m = DistanceMatcher(self.map, max_dist=max(50.0, 4 * sigma_m), obs_noise=sigma_m,
                            obs_noise_ne=2 * sigma_m, dist_noise=sigma_m, non_emitting_states=True,
                            max_lattice_width=8)
        states, _ = m.match([(float(b), float(a)) for a, b in zip(x, y)])
        nodes = m.path_pred_onlynodes
        out: list[int] = []
        for u, v in zip(nodes, nodes[1:]):
            s = self.edge_seg.get((int(u), int(v)))
            if s is not None and (not out or out[-1] != s):
                out.append(s)
        return out


def side_by_side(net, interval_s: float, sigma_m: float, n_traces: int, leuven_budget_s: float) -> dict:
    """Throughput (fixes/s, one core, wall and CPU) and accuracy of kerb, fastmm and
    leuvenmapmatching on the same ``n_traces`` synthetic traces of ``net``.

    Every matcher gets each trace in turn (who goes first alternates), so machine load hits
    all alike; per-network precomputes (kerb's grid and kernels, fastmm's UBODT) are timed
    apart as ``setup_s``.
    """
    from pipeline.match.evaluate import score_trip
    from pipeline.match.matcher import HmmMatcher
    from pipeline.match.synthetic import make_trace

    have = available()
    traces = [make_trace(net, 1000 + i, 3000.0, interval_s, sigma_m) for i in range(n_traces)]
    lengths = dict(enumerate(net.length))
    # kerb's per-network precompute, timed like fastmm's UBODT: the candidate grid, the router's
    # arrays and loading the compiled kernels (numba's disk cache) on a two-fix trip.
    net._grid = None
    t0 = time.perf_counter()
    km = HmmMatcher(net)
    km.warm_up()
    setup = {"kerb": time.perf_counter() - t0}
    kerb_mb = (net.grid.nbytes + km.router.cache.nbytes) / 2**20
    print(f"  kerb precompute: grid + router {setup['kerb']:.2f} s, {kerb_mb:.1f} MB in memory")
    runners = {"kerb": lambda tr: [(x[1], x[5]) for x in km.match("v", "t", tr.t, tr.lon, tr.lat).rows]}
    if have["fastmm"]:
        fm = FastmmPeer(net, delta_m=max(1000.0, 40.0 * interval_s * 2))
        setup["fastmm"] = fm.precompute_s
        print(f"  fastmm UBODT: delta {fm.delta_m:g} m, {fm.precompute_s:.1f} s, {fm.ubodt_mb:.0f} MB on disk")
        runners["fastmm"] = lambda tr: [(s, 1.0) for s in fm.match(tr.x, tr.y, tr.t, sigma_m)]
    else:
        print("  fastmm: not installed (pip install '.[bench]')")
    if have["leuvenmapmatching"] and have["rtree"]:
        lv = LeuvenPeer(net)
        setup["leuvenmapmatching"] = lv.precompute_s
        runners["leuvenmapmatching"] = lambda tr: [(s, 1.0) for s in lv.match(tr.x, tr.y, tr.t, sigma_m)]
    else:
        print("  leuvenmapmatching (+ rtree): not installed (pip install '.[bench]')")
    acc = {k: {"seconds": 0.0, "cpu": 0.0, "fixes": 0, "failed": 0, "scores": []} for k in runners}
    for i, tr in enumerate(traces):
        # Alternate who goes first, so that neither always runs right after the other's cache use.
        for name, run in (list(runners.items()) if i % 2 == 0 else list(runners.items())[::-1]):
            a = acc[name]
            if name == "leuvenmapmatching" and a["seconds"] > leuven_budget_s:
                continue  # pure Python: a few traces give its rate; all would take hours
            c0, t0 = time.process_time(), time.perf_counter()
            try:
                segs = run(tr)
            except Exception:  # a peer's own crash (leuvenmapmatching: KeyError in its index)
                segs = []  # scored as nothing matched, and counted
                a["failed"] += 1
            a["seconds"] += time.perf_counter() - t0
            a["cpu"] += time.process_time() - c0
            a["fixes"] += len(tr.t)
            a["scores"].append(score_trip([s for s, _ in segs], tr.truth, lengths, [f for _, f in segs],
                                          tr.truth_fraction))
    out = {}
    for name, a in acc.items():
        sc = a["scores"]
        common, m_len, t_len = (sum(s[k] for s in sc) for k in ("common_m", "matched_m", "true_m"))
        out[name] = {"traces": len(sc), "failed": a["failed"], "fixes": a["fixes"], "fixes_per_s": a["fixes"] / a["seconds"],
                     "fixes_per_cpu_s": a["fixes"] / a["cpu"] if a["cpu"] > 0 else None,
                     "setup_s": setup[name], "precision": common / m_len if m_len else 0.0,
                     "recall": common / t_len, "rmf": ((t_len - common) + (m_len - common)) / t_len}
        print(f"  {name:<18} {out[name]['fixes_per_s']:>9,.0f} fixes/s ({out[name]['fixes_per_cpu_s'] or 0:>9,.0f} per CPU s)  precision {out[name]['precision']:.4f}  "
              f"recall {out[name]['recall']:.4f}  RMF {out[name]['rmf']:.4f}  ({len(sc)} traces, {a['failed']} "
              f"crashed, setup {setup[name]:.1f} s)", flush=True)
    out["kerb_memory_mb"] = kerb_mb
    if "fastmm" in out:
        out["kerb_vs_fastmm_throughput"] = out["kerb"]["fixes_per_s"] / out["fastmm"]["fixes_per_s"]
        if out["fastmm"]["fixes_per_cpu_s"] and out["kerb"]["fixes_per_cpu_s"]:
            out["kerb_vs_fastmm_cpu"] = out["kerb"]["fixes_per_cpu_s"] / out["fastmm"]["fixes_per_cpu_s"]
        print(f"  kerb / fastmm: {out['kerb_vs_fastmm_throughput']:.2f}x wall, "
              f"{out.get('kerb_vs_fastmm_cpu', float('nan')):.2f}x CPU time")
        out["fastmm_delta_m"] = fm.delta_m
        out["fastmm_ubodt_mb"] = fm.ubodt_mb
    return out
