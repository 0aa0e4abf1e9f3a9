"""The nightly's export step, without the batch: which exports changed, one export, its record.

An export's fingerprint covers the network, the vehicle's planning inputs (the policy) or its
schedule rows (a per-problem table) and the pedestrian density; an unchanged fingerprint whose
file still loads is skipped. Each written file gets an ``exports`` row, a lineage sidecar and
its ``nightly_state`` entry in one stage run (:func:`record_export`).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from pipeline.db import stage_run
from pipeline.errors import KerbError
from pipeline.export.stage import POLICY
from pipeline.nightly import stages
from pipeline.nightly.lineage import input_files, schedule_runs, write_sidecar
from pipeline.nightly.state import POLICY_INPUTS, combine, get_state, rows_fingerprint, set_state, vehicle_fingerprint


def export_jobs(con, cfg, density_fp: str, problems: tuple | None = None) -> list[tuple]:
    """``(vehicle, problem, scope, fingerprint, path)`` of every export whose inputs changed.

    ``density_fp`` is the pedestrian density's fingerprint (the policy's weights read it).
    ``problems``: only these exports (default: the policy and every ``[plan] problems`` table).
    """
    return list(iter_export_jobs(con, cfg, density_fp, problems))


def iter_export_jobs(con, cfg, density_fp: str, problems: tuple | None = None) -> Iterator[tuple]:
    """:func:`export_jobs` one by one, in vehicle order (each as soon as its fingerprint is known)."""
    net = rows_fingerprint(con, "segments")
    for v in cfg.vehicles:
        vid = v.vehicle_id
        # The adaptive policy (what the car runs by default) is planned from the mined tables at
        # export time; the per-problem schedule tables of `kerb plan` are exported beside it.
        for problem in problems or (POLICY, *cfg.problems):
            scope = f"{vid}/{problem}"
            if problem == POLICY:
                fp = combine(net, vehicle_fingerprint(con, POLICY_INPUTS, vid), density_fp)
                ready = con.execute("SELECT count(*) FROM routes WHERE vehicle_id = ?", [vid]).fetchone()[0]
            else:
                fp = combine(net, rows_fingerprint(con, "schedules", "vehicle_id = ? AND problem = ?",
                                                   [vid, problem]))
                ready = con.execute("SELECT count(*) FROM schedules WHERE vehicle_id = ? AND problem = ?",
                                    [vid, problem]).fetchone()[0]
            path = cfg.export_dir / f"{vid}.{problem}.kerb"
            if get_state(con, "export", scope) == fp and stages.export_ok(path, cfg):
                continue
            if ready:
                yield vid, problem, scope, fp, path


def export_with(con, vid: str, problem: str, path: Path, cfg, knowledge):
    """One export; ``knowledge``: the policy's knowledge, or the error text of its worker task."""
    if isinstance(knowledge, str):  # the worker's KerbError for this vehicle
        raise KerbError(knowledge)
    return stages.export(con, vid, problem, path, cfg, knowledge=knowledge)


def record_export(con, vid: str, problem: str, path: Path, sha: str, scope: str, fp: str, extra_inputs: list) -> None:
    """The ``exports`` row, the lineage sidecar and the step's state of one written file, in one stage run."""
    runs = schedule_runs(con, vid, problem)
    with stage_run(con, "nightly.export", {"vehicle": vid, "problem": problem, "path": str(path)}) as rec:
        con.execute(
            "INSERT OR REPLACE INTO exports (vehicle_id, problem, path, schedule_run_id, run_id, export_sha256, "
            "exported_at) VALUES (?, ?, ?, ?, ?, ?, now())",
            [vid, problem, str(path), max(runs) if runs else None, rec.run_id, sha])
        write_sidecar(path, {
            "schema": "kerb.lineage/1", "vehicle_id": vid, "problem": problem, "export": path.name,
            "export_sha256": sha, "schedule_run_ids": runs, "export_run_id": rec.run_id,
            "inputs": [{"sha256": s, "kind": k, "path": p} for s, k, p in input_files(con, vid)] + extra_inputs,
        })
        set_state(con, "export", scope, fp, rec.run_id)
        rec.rows_out = 1
