"""The export step's heavy half on the cluster: each vehicle's policy planned on a worker.

Exporting the adaptive policy starts from :func:`pipeline.plan.knowledge.from_tables` (route
store, energy, Markov model, fleet densities and flows, and the realisation allowance measured
over every matched traversal against the decoded signals). That is seconds of Python per
vehicle, and for a fleet it was the largest step left in the single writer. Vehicles are
independent, so, as the mine stage does (:mod:`pipeline.mine.stage`), the writer ships each
vehicle's rows of the tables ``from_tables`` reads, plus the fleet-wide tables once, a worker
runs the very same ``from_tables`` against a private in-memory copy, then plans the policy and
builds its payload from it (:func:`pipeline.plan.vehicle_file.prepare_policy`: the policy's
solves, the geometry section and the block compression were the seconds left in the writer),
and the writer signs and writes the files in vehicle order. The signing key never leaves the
writer. The files are the same as exporting in process (tested).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable

from pipeline.dask_pool import private_db, to_wire
from pipeline.errors import KerbError
from pipeline.export.stage import POLICY
from pipeline.mine.stage import vehicle_table
from pipeline.plan.knowledge import from_tables
from pipeline.plan.vehicle_file import prepare_policy

#: Tables from_tables reads: the vehicle's rows of each, and fleet-wide ones in full (with the
#: network's segments and successors: the policy file's geometry section).
VEHICLE_TABLES = ("routes", "segment_energy", "transitions", "matched_segments", "can_signals", "segment_exhaust")
FLEET_TABLES = ("pedestrian_density", "segment_flow", "segments", "segment_successors")


def vehicle_rows(con, vehicle: str) -> tuple[str, dict]:
    """``(vehicle, {table: Arrow IPC bytes})``: the vehicle's rows that its knowledge is built from."""
    return vehicle, {t: vehicle_table(con, t, vehicle) for t in VEHICLE_TABLES}


def fleet_rows(con) -> dict:
    """``{table: Arrow IPC bytes}`` of the fleet-wide tables (sent to every worker once)."""
    return {t: to_wire(con.execute(f"SELECT * FROM {t}").to_arrow_table()) for t in FLEET_TABLES}


def knowledge_task(task: tuple[str, dict], fleet: dict):
    """One vehicle's policy, on a worker (private copy of its rows): the knowledge
    (:func:`pipeline.plan.knowledge.from_tables`), the policy planned from it and its payload
    (:func:`pipeline.plan.vehicle_file.prepare_policy`), everything the export does but sign and write.

    Returns
    -------
    PreparedPolicy or str
        The prepared policy, or the error text when the vehicle cannot be planned (a KerbError:
        the writer reports it for that vehicle, the others go on).
    """
    vehicle, tables = task
    con = private_db(dict(tables, **fleet))
    try:
        return prepare_policy(con, from_tables(con, vehicle))
    except KerbError as e:
        return str(e)
    finally:
        con.close()


def submit_knowledge(client, con, vehicles: Iterable[str]) -> dict:
    """vehicle -> Dask future of :func:`knowledge_task`, each submitted as soon as ``vehicles`` yields
    it (the fleet-wide tables are scattered before the first)."""
    out, fleet = {}, None
    for v in vehicles if client is not None else ():
        if fleet is None:
            fleet = client.scatter(fleet_rows(con), broadcast=True)
        out[v] = client.submit(knowledge_task, vehicle_rows(con, v), fleet, pure=False)
    return out


class PolicyAhead:
    """The policies of a batch's export step, submitted to the cluster as early as their inputs exist.

    :meth:`submit` right after the mine step (the nightly's ``policy_ahead``), :meth:`knowledge`
    at the export step: a policy submitted ahead is used when its export fingerprint is still
    the same (plan and validate do not write what a policy reads); any other is submitted then.
    """

    def __init__(self):
        self._ahead: dict = {}  # vehicle -> (export fingerprint, future)

    def submit(self, cluster, con, jobs: Iterable[tuple]) -> None:
        """Submit the policy exports among ``jobs`` (:func:`pipeline.nightly.exporting.iter_export_jobs`
        rows), each as soon as ``jobs`` yields it: the workers start on the first vehicles while this
        process fingerprints the others. A single policy export is left to the export step (in
        process: shipping one vehicle's rows costs more than it saves)."""
        policies = ((vid, fp) for vid, problem, _, fp, _ in jobs if problem == POLICY)
        head = list(itertools.islice(policies, 2))
        if len(head) < 2:
            return
        fps = {}

        def vehicles():
            for vid, fp in itertools.chain(head, policies):
                fps[vid] = fp
                yield vid

        futs = submit_knowledge(cluster.client(), con, vehicles())
        self._ahead.update({vid: (fps[vid], fut) for vid, fut in futs.items()})

    def knowledge(self, cluster, con, jobs: list[tuple]) -> dict:
        """vehicle -> future of the prepared policy of each policy export in ``jobs`` (none: serial)."""
        out = {}
        for vid, problem, _, fp, _ in jobs:
            pre = self._ahead.pop(vid, None) if problem == POLICY else None
            if pre is not None and pre[0] == fp:
                out[vid] = pre[1]
        rest = [vid for vid, problem, *_ in jobs if problem == POLICY and vid not in out]
        return out | submit_knowledge(cluster.client() if len(rest) > 1 else None, con, rest)
