"""The nightly's inbox hashing on threads, and its wall-time account (:mod:`pipeline.nightly.timing`)."""

from __future__ import annotations

import hashlib

from pipeline.db import connect
from pipeline.nightly import timing
from pipeline.nightly.state import FileHashes


def test_prefetch_on_threads_equals_hashing_one_by_one(tmp_path):
    files = []
    for k in range(6):
        p = tmp_path / "inbox" / f"f{k}.csv"
        p.parent.mkdir(exist_ok=True)
        p.write_bytes(bytes([k]) * (70_000 + 1000 * k))
        files.append(p)
    con = connect(tmp_path / "a.duckdb")
    h = FileHashes(con)
    started = []
    assert h.prefetch(files[:4], 2, before=lambda: started.append(1)) == 4 and started == [1]
    assert h.prefetch(files[:4], 2, before=lambda: started.append(2)) == 0 and started == [1]  # all cached
    got = [h.sha256(f) for f in files]  # the last two hashed here, one by one
    assert got == [hashlib.sha256(f.read_bytes()).hexdigest() for f in files]
    h.flush()
    rows = con.execute("SELECT path, sha256 FROM nightly_files ORDER BY path").fetchall()
    assert rows == sorted((str(f.resolve()), s) for f, s in zip(files, got))
    con.close()


def test_phases_count_each_second_once(monkeypatch):
    clock = iter(range(0, 1000))
    monkeypatch.setattr(timing.time, "perf_counter", lambda: float(next(clock)))
    ph = timing.Phases()                # t = 0
    with ph("ingest"):                  # 1
        with ph("ingest.wait"):         # 2
            ph.add("ingest.parse", 0.5)  # moved out of ingest.wait
        # ingest.wait ends at 3
    # ingest ends at 4
    with ph("match"):                   # 5 .. 6
        pass
    out = ph.report()                   # wall = 7
    assert out == {"ingest.wait": 0.5, "ingest.parse": 0.5, "ingest": 2.0, "match": 1.0, "rest": 3.0}
    assert sum(out.values()) == 7.0
