"""``kerb nightly``: one incremental, crash-safe batch over the configured inputs.

Order: network (only when the OSM file or its options changed) -> ingest new inbox files ->
match unmatched trips -> re-mine vehicles whose trips changed -> re-plan vehicles whose mined
model or the pedestrian density changed (with a cluster, the changed policies are submitted
first) -> validate a sample (when the validate stage exists) -> export schedules that changed.
Every step compares the fingerprint of its inputs with the one recorded in ``nightly_state``
and is skipped when equal: a batch with no new files only hashes what changed on disk.

Scale-out: with ``--workers N`` (or ``--scheduler ADDR``) one Dask cluster, started in the background
once the inbox has a new file, is shared by every distributing step (:class:`pipeline.dask_pool.SharedCluster`):
GPS parsing and CAN decoding (:mod:`pipeline.nightly.cluster_ingest`, in writer order, a few files a
task, while the writer writes the vehicles before), matching, mining, planning Problem 2 (the
closed-form problems are planned here while the workers build the policies) and each export's
policy (:mod:`pipeline.nightly.cluster_export`). This process is the single DuckDB writer, its queries
on the cores local workers leave (:func:`pipeline.dask_pool.writer_threads`). Results do not depend on
the number of workers for ingest, mine, plan and export (tested); matching is the match stage's own
contract. The summary's ``phases_s`` says where the wall time went (:mod:`pipeline.nightly.timing`).

Crash safety comes from the stages (each commits its rows and its ``runs`` row in one
transaction; a file is marked ingested in the transaction of its rows) plus the order used
here: a step's state is recorded *after* the step committed, so a kill in between only makes
the next batch redo that step, and every step replaces its own results (no duplicates).
"""

from __future__ import annotations

import os
import time
import traceback
from pathlib import Path

from pipeline import progress
from pipeline.dask_pool import SharedCluster, writer_threads
from pipeline.ingest.textio import limits
from pipeline.db import connect, snapshot_path, stage_run
from pipeline.errors import KerbError
from pipeline.export.stage import POLICY
from pipeline.nightly import stages
from pipeline.nightly.cluster_export import PolicyAhead
from pipeline.nightly.cluster_ingest import Ahead
from pipeline.nightly.config import NightlyConfig, load_config
from pipeline.nightly.lineage import record_plan_lineage
from pipeline.nightly.snapshot import clean_stale, maybe_publish, publish_snapshot
from pipeline.nightly.exporting import export_jobs, export_with, iter_export_jobs, record_export
from pipeline.nightly.inbox import new_density_files, new_inbox_files
from pipeline.nightly.state import (MINE_INPUTS, PLAN_INPUTS, FileHashes, combine, get_state, ingested_set,
                                    rows_fingerprint, set_state, vehicle_fingerprint)
from pipeline.nightly.timing import Phases
from pipeline.plan.schedule import CLOSED_FORM_PROBLEMS

#: Seconds between two snapshots published after stage commits (readers' staleness bound).
SNAPSHOT_EVERY_S = 30.0


def _record(con, step: str, items: list[tuple[str, str]], vehicles_for_lineage: list[str] = (),
            osm_sha: str | None = None) -> None:
    """Record completed steps (and plan lineage) in one small transaction of our own."""
    with stage_run(con, f"nightly.{step}", {"scopes": [s for s, _ in items]}) as rec:
        for v in vehicles_for_lineage:
            rec.rows_out += record_plan_lineage(con, v, osm_sha)
        for scope, fp in items:
            set_state(con, step, scope, fp, rec.run_id)


class _Batch:
    """State of one batch: the connection, the config, and what each step did."""

    def __init__(self, cfg: NightlyConfig, db_path: Path, workers: int, scheduler: str | None, phases: Phases):
        self.cfg, self.db_path, self.workers, self.scheduler = cfg, db_path, workers, scheduler
        self.phases = phases
        self.con = connect(db_path)
        if (threads := writer_threads(workers, scheduler)) is not None:  # the local workers' cores are theirs
            self.con.execute(f"SET threads = {threads}")
        self.summary: dict = {"config": str(cfg.path), "db": str(db_path), "steps": {}}
        self.hashes = FileHashes(self.con)
        self.osm_sha = None
        self.policies = PolicyAhead()
        self.cluster = SharedCluster(workers, scheduler)
        self._published: float | None = None

    def address(self) -> str | None:
        """The Dask scheduler every distributing stage uses (a local cluster starts on first use)."""
        with self.phases("cluster.start"):  # waiting for the background start, if still running
            return self.cluster.address()

    def committed(self) -> None:
        """After a stage commit: publish a snapshot for readers, at most every :data:`SNAPSHOT_EVERY_S` s
        (one per vehicle's commit copied the growing file 40 times for 20 vehicles)."""
        now = time.monotonic()
        if self._published is None or now - self._published >= SNAPSHOT_EVERY_S:
            with self.phases("snapshot"):
                maybe_publish(self.con, self.db_path)
            self._published = now

    def note(self, step: str, value) -> None:
        self.summary["steps"][step] = value

    def guard(self, step: str, scope: str, fn, *args, any_error: bool = False):
        """Run one vehicle's step; bad input of one vehicle must not stop the fleet's batch.

        The error is kept in the summary (the state is not recorded: the next batch tries again);
        the CLI exits non-zero when any step failed. ``any_error``: also catch bugs (validation
        checks the results, it must not hold back the exports); their traceback goes to stderr.
        """
        try:
            return fn(*args)
        except Exception as e:
            if not (isinstance(e, KerbError) or any_error):
                raise
            if not isinstance(e, KerbError):
                traceback.print_exc()
                e = f"{type(e).__name__}: {e}"
            self.summary.setdefault("errors", []).append(f"{step} {scope}: {e}")
            progress.step(f"nightly: {step} {scope} failed: {e}")
            return None

    # -- network ---------------------------------------------------------------------------
    def network(self) -> None:
        cfg = self.cfg
        self.osm_sha = self.hashes.sha256(cfg.osm)
        fp = combine(self.osm_sha, cfg.max_segment_m, cfg.build_sumo)
        has_segments = self.con.execute("SELECT count(*) FROM segments").fetchone()[0] > 0
        if has_segments and get_state(self.con, "network") == fp:
            self.note("network", "unchanged")
            return
        meta = dict(self.con.execute("SELECT key, value FROM network_meta").fetchall())
        if (has_segments and meta.get("source_sha256") == self.osm_sha
                and float(meta.get("max_segment_m", "nan")) == cfg.max_segment_m
                and (bool(meta.get("sumo_net")) or not cfg.build_sumo)):
            # Built by `kerb network build` from the same file and options: adopt it, no rebuild.
            _record(self.con, "network", [("", fp)])
            self.note("network", "adopted (already built from the same OSM file)")
            return
        progress.step(f"nightly: building network from {cfg.osm}")
        out = stages.build_network(self.con, cfg, self.db_path)
        _record(self.con, "network", [("", fp)])
        self.committed()
        self.note("network", out)

    # -- ingest ----------------------------------------------------------------------------
    def ingest(self) -> bool:
        con, cfg = self.con, self.cfg
        done: dict = {}
        any_new = False
        with self.phases("ingest.scan"):  # hashing the inbox (cached by size and mtime)
            already = ingested_set(con)
            todo = new_inbox_files(cfg, self.hashes, already, self.workers, self.cluster.start)
        shas = {str(f): sha for _, _, new in todo for f, sha in new}
        with self.phases("cluster.start"):  # the first submission waits for the workers
            ahead = Ahead(self.cluster, todo)
        for v, kind, new in todo:
            any_new = True
            progress.step(f"nightly: ingest {kind} {v.vehicle_id}: {len(new)} new file(s)")
            agg: dict = {}
            with self.phases("ingest.wait"):  # the workers' parsed files of this vehicle
                ready = ahead.take(kind, new)
            with self.phases("ingest.write"):
                results = self._ingest_files(v, kind, new, ready, shas)
            for r in results:
                for k, val in (r or {}).items():
                    if isinstance(val, (int, float)) and not isinstance(val, bool):
                        agg[k] = agg.get(k, 0) + val
            done[f"{v.vehicle_id}/{kind}"] = agg
            self.committed()
        warnings: list[str] = []
        density_new = new_density_files(cfg, self.hashes, already, warnings)
        if warnings:
            self.summary.setdefault("warnings", []).extend(warnings)
        if density_new:
            any_new = True
            progress.step(f"nightly: ingest density: {len(density_new)} new file(s)")
            res = [self.guard("ingest", f"density {f.name}", stages.ingest_density, con, f, src.locations,
                              src.osm is not None)
                   for f, src in density_new]
            res = [r for r in res if r is not None]
            if any(r.get("files", 1) for r in res if isinstance(r, dict)):
                done["density"] = res
                self.committed()
            else:  # layouts keyed on more than the file (footfall + locations) were already in
                any_new = bool(done)
        if ahead.tasks:
            self.summary["ingest_on_cluster"] = {"files": ahead.files_on_cluster, "tasks": ahead.tasks}
        self.note("ingest", done or "no new files")
        return any_new

    def _ingest_files(self, v, kind: str, new: list, ahead: dict, shas: dict) -> list:
        """Ingest one vehicle's new files of one kind; a broken file is reported, the others go on."""
        con, files = self.con, [f for f, _ in new]
        if kind == "gps":  # all files at once (parsed ahead on the cluster), one transaction
            out = self.guard("ingest", f"{v.vehicle_id}/gps", stages.ingest_gps_batch, con, files, v,
                             self.workers, self.address(), ahead, shas)
        elif kind == "can" and v.dbc:  # all logs at once (decoded ahead on the cluster), one re-split
            out = self.guard("ingest", f"{v.vehicle_id}/can", stages.ingest_can_batch, con, files, v,
                             self.workers, self.address(), ahead, shas)
        else:  # file by file
            return [self.guard("ingest", f"{v.vehicle_id}/{kind} {f.name}", stages.ingest, con, kind, [f], v)
                    for f in files]
        self.phases.add("ingest.parse", (out or {}).get("parse_s", 0.0))  # serial parsing, in this process
        for e in (out or {}).get("errors", []):
            self.summary.setdefault("errors", []).append(f"ingest {v.vehicle_id}/{kind}: {e}")
            progress.step(f"nightly: ingest {v.vehicle_id}/{kind} failed: {e}")
        return [out]

    # -- match -----------------------------------------------------------------------------
    def match(self) -> None:
        n = self.con.execute("SELECT count(*) FROM trips WHERE NOT coalesce(matched, false)").fetchone()[0]
        if n == 0:
            self.note("match", "no unmatched trips")
            return
        progress.step(f"nightly: matching {n} trip(s)")
        self.note("match", stages.match(self.con, self.workers, self.address()))
        self.committed()

    # -- mine / plan / validate / export, per vehicle -------------------------------------------
    def _density_fp(self) -> str:
        return rows_fingerprint(self.con, "pedestrian_density")

    def _batched(self, step: str, todo: list[tuple[str, str]], run) -> dict:
        """Run ``run(vehicles)`` for all changed vehicles at once (one stage run, one cluster use).

        Bad input of one vehicle must not hold back the others: when the batch fails with a
        KerbError, each vehicle is retried on its own and only the failing ones are reported.
        Returns vehicle -> result of the vehicles that completed (their state is recorded).
        """
        vids = [v for v, _ in todo]
        try:
            res = run(vids)
            done = {v: res for v in vids}
        except KerbError:
            done = {}
            for v in vids:
                r = self.guard(step, v, run, [v])
                if r is not None:
                    done[v] = r
        if done:
            _record(self.con, step, [(v, fp) for v, fp in todo if v in done],
                    **({"vehicles_for_lineage": [v for v in vids if v in done], "osm_sha": self.osm_sha}
                       if step == "plan" else {}))
            self.committed()
        return done

    def mine(self) -> list[str]:
        with self.phases("mine.check"):  # the fingerprints of every vehicle's inputs
            todo = []
            net = rows_fingerprint(self.con, "segments")
            for v in self.cfg.vehicles:
                vid = v.vehicle_id
                fp = combine(net, vehicle_fingerprint(self.con, MINE_INPUTS, vid), self._density_fp())
                if get_state(self.con, "mine", vid) == fp:
                    continue
                if not self.con.execute("SELECT count(*) FROM matched_segments WHERE vehicle_id = ?",
                                        [vid]).fetchone()[0]:
                    continue  # nothing matched yet for this vehicle: nothing to mine
                todo.append((vid, fp))
        if not todo:
            self.note("mine", "unchanged")
            return []
        progress.step(f"nightly: mining {len(todo)} vehicle(s)")
        done = self._batched("mine", todo, lambda vids: stages.mine(self.con, vids, self.workers, self.address()))
        self.note("mine", {v: r["energy"].get(v, {}) if isinstance(r.get("energy"), dict) else r
                           for v, r in done.items()} | ({"batch": next(iter(done.values()))} if done else {}))
        return list(done)

    def plan(self) -> list[str]:
        cfg, todo = self.cfg, []
        with self.phases("plan.check"):
            for v in cfg.vehicles:
                vid = v.vehicle_id
                fp = combine(vehicle_fingerprint(self.con, PLAN_INPUTS, vid), self._density_fp(), cfg.problems,
                             cfg.energy_statistic)
                if get_state(self.con, "plan", vid) == fp:
                    continue
                if not self.con.execute("SELECT count(*) FROM routes WHERE vehicle_id = ?", [vid]).fetchone()[0]:
                    continue  # not mined yet (no trips): nothing to plan
                todo.append((vid, fp))
        if not todo:
            self.note("plan", "unchanged")
            return []
        progress.step(f"nightly: planning {len(todo)} vehicle(s) ({', '.join(cfg.problems)})")

        def run(vids):  # closed-form problems here: cheaper than shipping, and the workers have the policies
            on = {p: (1, None) if p in CLOSED_FORM_PROBLEMS else (self.workers, self.address()) for p in cfg.problems}
            return {p: stages.plan(self.con, vids, p, cfg, *on[p]) for p in cfg.problems}

        done = self._batched("plan", todo, run)
        self.note("plan", {v: {p: (r[p].get("vehicles") or {}).get(v, r[p]) for p in r} for v, r in done.items()})
        return list(done)

    def validate(self) -> None:
        cfg = self.cfg
        if cfg.validate_trips <= 0:
            self.note("validate", "skipped (disabled)")
            return
        out = {}
        for v in cfg.vehicles:
            vid = v.vehicle_id
            fp = combine(rows_fingerprint(self.con, "schedules", "vehicle_id = ?", [vid]), cfg.validate_trips,
                         cfg.budget_kwh)
            if get_state(self.con, "validate", vid) == fp:
                continue
            if not self.con.execute("SELECT count(*) FROM schedules WHERE vehicle_id = ?", [vid]).fetchone()[0]:
                continue
            progress.step(f"nightly: validating {vid} on {cfg.validate_trips} trip(s)")
            out[vid] = self.guard("validate", vid, stages.validate, self.con, vid, cfg, self.db_path, any_error=True)
            if out[vid] is None:
                continue
            _record(self.con, "validate", [(vid, fp)])
            self.committed()
        self.note("validate", out or "unchanged")

    def policy_ahead(self) -> None:
        """The changed policies go to the cluster before the plan step: they read only mined
        tables (plan and validate write none), so workers plan them while this process plans."""
        if not self.cluster.serial:
            with self.phases("export.submit"):
                self.policies.submit(self.cluster, self.con,
                                     iter_export_jobs(self.con, self.cfg, self._density_fp(), problems=(POLICY,)))

    def export(self) -> None:
        cfg, con = self.cfg, self.con
        out = {}
        cfg.export_dir.mkdir(parents=True, exist_ok=True)
        with self.phases("export.check"):
            jobs = export_jobs(con, cfg, self._density_fp())
        # The policies are planned and packed on the workers (one vehicle a task, most of them
        # submitted by policy_ahead) while this process signs and writes the files in order;
        # serially each is built inside its export.
        with self.phases("export.submit"):  # reading and shipping each vehicle's rows to the workers
            knowledge = self.policies.knowledge(self.cluster, con, jobs)
        # The schedule tables first (no worker needed): the policies have that long to finish.
        for vid, problem, scope, fp, path in sorted(jobs, key=lambda job: job[1] == POLICY):
            kn = knowledge.pop(vid, None) if problem == POLICY else None
            if kn is not None and hasattr(kn, "result"):
                with self.phases("export.wait"):  # the worker's knowledge of this vehicle
                    kn = kn.result()
            res = self.guard("export", scope, export_with, con, vid, problem, path, cfg, kn)
            if res is None:
                continue
            record_export(con, vid, problem, path, self.hashes.sha256(path), scope, fp,
                          [{"sha256": self.osm_sha, "kind": "osm", "path": str(cfg.osm)}] if self.osm_sha else [])
            out[scope] = {"path": str(path), **(res if isinstance(res, dict) else {})}
        self.note("export", out or "unchanged")


def run_nightly(config_path: str | os.PathLike, db_path: str | os.PathLike, workers: int = 1,
                scheduler: str | None = None) -> dict:
    """Run one incremental nightly batch.

    Parameters
    ----------
    config_path : path
        The ``kerb.toml`` (see :mod:`pipeline.nightly.config`).
    db_path : path
        The DuckDB file written (created when absent).
    workers : int
        Dask workers for the heavy stages (1 = serial, in process).
    scheduler : str, optional
        Address of an existing Dask scheduler (``tcp://host:8786``) instead of a local cluster.

    Returns
    -------
    dict
        What each step did (``"unchanged"`` when skipped), the snapshot path and the wall time.
    """
    t0 = time.perf_counter()
    ph = Phases()
    with ph("start"):
        cfg = load_config(config_path)
        b = _Batch(cfg, Path(db_path), workers, scheduler, ph)
    try:
        with ph("start"):
            clean_stale(b.db_path)
        with ph("network"):
            b.network()
        with limits(max_decompressed_bytes=cfg.max_decompressed_bytes), ph("ingest"):  # [ingest] of kerb.toml
            b.ingest()
        for step in (b.match, b.mine, b.policy_ahead, b.plan, b.validate, b.export):
            with ph(step.__name__):
                step()
        b.cluster.close_in_background()  # the steps below write here only
        with ph("finish"):
            b.hashes.flush()
            with stage_run(b.con, "nightly", {"config": str(cfg.path), "workers": workers,
                                              "scheduler": scheduler}) as rec:
                rec.message = "; ".join(f"{k}: {v if isinstance(v, str) else 'done'}"
                                        for k, v in b.summary["steps"].items())
        worked = any(not isinstance(v, str) for v in b.summary["steps"].values())
        snap = snapshot_path(b.db_path)
        # A batch that changed nothing leaves the last snapshot as it is (no copy of a big file).
        with ph("snapshot"):
            b.summary["snapshot"] = str(publish_snapshot(b.con, b.db_path) if worked or not snap.exists() else snap)
        b.summary["writer_threads"] = b.con.execute("SELECT current_setting('threads')").fetchone()[0]
        b.summary["export_dir"] = str(cfg.export_dir)
        b.summary["report_dir"] = str(cfg.report_dir)
    finally:
        with ph("cluster.close"):
            b.cluster.close()
            b.con.close()
    b.summary["wall_s"] = round(time.perf_counter() - t0, 3)
    b.summary["phases_s"] = ph.report()
    return b.summary
