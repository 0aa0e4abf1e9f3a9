"""Ingest throughput: GPS CSV rows/s (1 M synthetic rows) and CAN decode frames/s.

GPS: a 1 M-row CSV is generated in a temp dir (streamed to disk), then ingested by
``kerb ingest gps`` in a child process, so its peak RSS is measured on its own. The reader
streams (flat memory); what grows is DuckDB's transaction-local storage, because a file's
rows are committed in one transaction (~150 B per row before the commit compresses them). Peers on the same file: DuckDB ``read_csv`` into a table
and ``pandas.read_csv`` (both load and parse only: no validation, quarantine or trips).
CAN: the real RAV4 candump log (98,800 frames) when ../shared is there, else a synthetic
log; kerb's read + decode + 1 Hz grid vs python-can reading alone.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.child_rss import run_measured

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "bench" / "out"
N_ROWS = int(os.environ.get("KERB_BENCH_GPS_ROWS", "1000000"))
RAV4 = REPO.parent / "shared" / "data" / "can"


def _write_csv(path: Path, n: int) -> None:
    t0 = 1_714_557_600
    with open(path, "w") as f:
        f.write("time,lat,lon,speed\n")
        for i in range(n):
            # a 10 m/s drive with a 10-minute pause every 3000 s (trips), 1 Hz
            t = t0 + i + (i // 3000) * 600
            d = (i % 3000) * 10.0
            f.write(f"{t},{60.17 + d * 0.7071 / 111195:.7f},{24.94 + d * 0.7071 / 55600:.7f},10.0\n")


def _child(code: str) -> tuple[dict, float]:
    """Run code in a child python; returns (its JSON stdout, its peak RSS in MB)."""
    return _child_args(code, [])


def bench_gps(tmp: Path) -> dict:
    csv = tmp / "gps_1m.csv"
    t = time.perf_counter()
    _write_csv(csv, N_ROWS)
    gen_s = time.perf_counter() - t
    size_mb = csv.stat().st_size / 1e6
    kerb, rss = _child(
        "import json,time\nfrom pipeline.db import connect\nfrom pipeline.ingest.gps.stage import ingest_gps\n"
        f"con=connect({str(tmp / 'k.duckdb')!r}); t=time.perf_counter()\n"
        f"r=ingest_gps(con,[{str(csv)!r}],vehicle='bench'); s=time.perf_counter()-t\n"
        "print(json.dumps({'s':s,'ok':r['rows_ok'],'bad':r['rows_bad'],'trips':r['trips']['trips']}))")
    duck, _ = _child(
        "import json,time,duckdb\ncon=duckdb.connect(); t=time.perf_counter()\n"
        f"con.execute(\"CREATE TABLE g AS SELECT * FROM read_csv('{csv}')\"); s=time.perf_counter()-t\n"
        "print(json.dumps({'s':s,'n':con.execute('select count(*) from g').fetchone()[0]}))")
    pdres, pd_rss = _child(
        "import json,time,pandas as pd\nt=time.perf_counter()\n"
        f"df=pd.read_csv({str(csv)!r}); s=time.perf_counter()-t\nprint(json.dumps({{'s':s,'n':len(df)}}))")
    return {
        "rows": N_ROWS, "file_mb": round(size_mb, 1), "generate_s": round(gen_s, 2),
        "kerb_s": round(kerb["s"], 2), "kerb_rows_per_s": round(N_ROWS / kerb["s"]),
        "kerb_rows_ok": kerb["ok"], "kerb_rows_bad": kerb["bad"], "kerb_trips": kerb["trips"],
        "kerb_peak_rss_mb": rss and round(rss, 1), "kerb_peak_rss_bytes_per_row": rss and round(rss * 1024 * 1024 / N_ROWS),
        "duckdb_read_csv_rows_per_s": round(duck["n"] / duck["s"]),
        "pandas_read_csv_rows_per_s": round(pdres["n"] / pdres["s"]),
        "ratio_kerb_vs_duckdb": round((N_ROWS / kerb["s"]) / (duck["n"] / duck["s"]), 3),
        "ratio_kerb_vs_pandas": round((N_ROWS / kerb["s"]) / (pdres["n"] / pdres["s"]), 3),
    }


#: Batched vs per-file GPS: files of a vehicle's nightly delivery (one per day), fixes per file.
BATCH_FILES = int(os.environ.get("KERB_BENCH_GPS_FILES", "60"))
BATCH_FIXES = int(os.environ.get("KERB_BENCH_GPS_FIX_PER_FILE", "3000"))

_INGEST_CHILD = """
import json, sys, time
from pipeline.db import connect
mode, db, files = sys.argv[1], sys.argv[2], sys.argv[3:]
con = connect(db)
t = time.perf_counter()
if mode == "per_file":
    from pipeline.ingest.gps.stage import ingest_gps
    r = ingest_gps(con, files, vehicle="bench")
else:
    from pipeline.ingest.gps.batch import ingest_gps_batch
    r = ingest_gps_batch(con, files, vehicle="bench", workers=int(mode.split("_")[1]))
s = time.perf_counter() - t
q = {"gps_points": "SELECT * FROM gps_points ORDER BY ALL",
     "quarantine": "SELECT source_path, row_number, reason, raw FROM quarantine ORDER BY ALL",
     "ingested_files": "SELECT sha256, rows_ok, rows_bad FROM ingested_files ORDER BY ALL",
     "trips": "SELECT vehicle_id, trip_id, t_start, t_end, n_points, short FROM trips ORDER BY ALL"}
import hashlib
digest = hashlib.sha256(repr([con.execute(x).fetchall() for x in q.values()]).encode()).hexdigest()
print(json.dumps({"s": s, "ok": r["rows_ok"], "digest": digest}))
"""


def bench_gps_batch(tmp: Path) -> dict:
    """Fixes/s of a vehicle's daily GPS files: per file, batched serial, batched on 2 Dask workers."""
    folder = tmp / "days"
    folder.mkdir()
    files = []
    for k in range(BATCH_FILES):
        p = folder / f"day{k:03d}.csv"
        t0 = 1_714_557_600 + 86_400 * k
        with open(p, "w") as f:
            f.write("time,lat,lon,speed\n")
            for i in range(BATCH_FIXES):  # two trips a day, 1 Hz
                t = t0 + i + (i >= BATCH_FIXES // 2) * 3600
                d = (i % (BATCH_FIXES // 2)) * 10.0
                f.write(f"{t},{60.17 + d * 0.7071 / 111195:.7f},{24.94 + d * 0.7071 / 55600:.7f},10.0\n")
        files.append(str(p))
    out = {"files": BATCH_FILES, "fixes": BATCH_FILES * BATCH_FIXES}
    for mode in ("per_file", "batch_1", "batch_2"):
        r, rss = _child_args(_INGEST_CHILD, [mode, str(tmp / f"{mode}.duckdb"), *files])
        out[mode] = {"s": round(r["s"], 2), "fixes_per_s": round(r["ok"] / r["s"]), "digest": r["digest"]}
    out["identical_tables"] = out["per_file"]["digest"] == out["batch_1"]["digest"] == out["batch_2"]["digest"]
    out["speedup_batch_1"] = round(out["per_file"]["s"] / out["batch_1"]["s"], 2)
    out["speedup_batch_2"] = round(out["per_file"]["s"] / out["batch_2"]["s"], 2)
    return out


def _child_args(code: str, args: list[str]) -> tuple[dict, float]:
    cp, peak_mb = run_measured([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=REPO,
                               env=dict(os.environ, KERB_PROGRESS="0"), check=True)
    return json.loads(cp.stdout.strip().splitlines()[-1]), peak_mb


def bench_can(tmp: Path) -> dict:
    log = RAV4 / "comma2k19_rav4_2018-08-02_seg40.candump.log.gz"
    dbc = RAV4 / "toyota_new_mc_pt.dbc"
    smap = tmp / "rav4.toml"
    smap.write_text('[signals]\nspeed_kmh = "SPEED.SPEED"\nengine_running = "ENGINE_RPM.ENGINE_RUNNING"\n'
                    'rpm = "ENGINE_RPM.RPM"\n')
    source = "rav4 (real)"
    if not log.exists():
        sys.path.insert(0, str(REPO))
        import cantools

        from tests.ingest_fixtures import TEST_DBC, TEST_MAP, can_messages, write_candump

        dbc = tmp / "t.dbc"
        dbc.write_text(TEST_DBC)
        smap.write_text(TEST_MAP)
        log = write_candump(tmp / "synthetic.log", can_messages(cantools.database.load_file(str(dbc)), n_s=4000))
        source = "synthetic"
    kerb, _ = _child(
        "import json,time\nfrom pipeline.db import connect\nfrom pipeline.ingest.can.stage import ingest_can\n"
        f"con=connect({str(tmp / 'c.duckdb')!r}); t=time.perf_counter()\n"
        f"r=ingest_can(con,[{str(log)!r}],vehicle='v',dbc={str(dbc)!r},signals={str(smap)!r}); s=time.perf_counter()-t\n"
        "print(json.dumps({'s':s,'read':r['frames_read'],'dec':r['frames_decoded'],'unk':r['frames_unknown']}))")
    peer, _ = _child(
        "import json,time,can,gzip\nt=time.perf_counter()\n"
        f"p={str(log)!r}\nf=gzip.open(p,'rt') if p.endswith('.gz') else open(p)\n"
        "n=sum(1 for _ in can.CanutilsLogReader(f)); s=time.perf_counter()-t\nprint(json.dumps({'s':s,'n':n}))")
    return {
        "log": source, "frames_read": kerb["read"], "frames_decoded": kerb["dec"], "frames_unknown": kerb["unk"],
        "kerb_s": round(kerb["s"], 2), "kerb_frames_per_s": round(kerb["read"] / kerb["s"]),
        "python_can_read_only_frames_per_s": round(peer["n"] / peer["s"]),
        "ratio_kerb_vs_python_can_read": round((kerb["read"] / kerb["s"]) / (peer["n"] / peer["s"]), 3),
    }


def bench_can_vector(tmp: Path) -> dict:
    """kerb's numpy parse + vectorised decode vs python-can + cantools frame by frame (same output;
    the reference decode is :func:`tests.can_reference.reference_decode`, as the test compares)."""
    sys.path.insert(0, str(REPO))
    import cantools

    from tests.ingest_fixtures import TEST_DBC, TEST_MAP, can_messages, write_candump

    dbc = tmp / "v.dbc"
    dbc.write_text(TEST_DBC)
    smap = tmp / "v.toml"
    smap.write_text(TEST_MAP)
    log = write_candump(tmp / "vector.log", can_messages(cantools.database.load_file(str(dbc)), n_s=10_000))
    code = ("import json,time\nfrom pipeline.ingest.can.read import load_dbc, read_frames, decode_frames, iter_frames\n"
            "from pipeline.ingest.signals import load_signal_map\nfrom tests.can_reference import reference_decode\n"
            f"db=load_dbc({str(dbc)!r}); sm=load_signal_map({str(smap)!r}, db)\n"
            "t=time.perf_counter(); c=time.process_time()\n"
            f"d=decode_frames(read_frames({str(log)!r}, None, []), db, sm) if MODE == 'kerb' else "
            f"reference_decode(iter_frames({str(log)!r}, None, []), db, sm)\n"
            "print(json.dumps({'s': time.perf_counter()-t, 'cpu': time.process_time()-c, 'n': d.frames_read,"
            " 'dec': d.frames_decoded, 'samples': sum(len(t) for t, _ in d.samples.values())}))")
    kerb, _ = _child("MODE='kerb'\n" + code)
    ref, _ = _child("MODE='ref'\n" + code)
    assert (kerb["n"], kerb["dec"], kerb["samples"]) == (ref["n"], ref["dec"], ref["samples"])
    return {"frames": kerb["n"], "frames_decoded": kerb["dec"],
            "kerb_frames_per_s": round(kerb["n"] / kerb["s"]), "kerb_frames_per_cpu_s": round(kerb["n"] / kerb["cpu"]),
            "python_can_cantools_frames_per_s": round(ref["n"] / ref["s"]),
            "python_can_cantools_frames_per_cpu_s": round(ref["n"] / ref["cpu"]),
            "speedup_cpu": round(ref["cpu"] / kerb["cpu"], 1)}


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="kerb_bench_ingest_") as d:
        tmp = Path(d)
        if os.environ.get("KERB_BENCH_INGEST") == "gps_batch":  # just the batched-vs-per-file figures
            res = {"gps_batch": bench_gps_batch(tmp)}
        else:
            res = {"gps_csv": bench_gps(tmp), "can_decode": bench_can(tmp), "can_vector": bench_can_vector(tmp),
                   "gps_batch": bench_gps_batch(tmp)}
    b = res["gps_batch"]
    print(f"GPS daily files ({b['files']} x {b['fixes'] // b['files']:,} fixes): per file {b['per_file']['fixes_per_s']:,} "
          f"fixes/s, batched {b['batch_1']['fixes_per_s']:,} fixes/s (x{b['speedup_batch_1']}), batched on 2 Dask "
          f"workers {b['batch_2']['fixes_per_s']:,} fixes/s (x{b['speedup_batch_2']}); identical tables: "
          f"{b['identical_tables']}")
    (OUT / "bench_ingest.json").write_text(json.dumps(res, indent=2) + "\n")
    if "gps_csv" not in res:
        return
    g, c, v = res["gps_csv"], res["can_decode"], res["can_vector"]
    print(f"GPS CSV ingest: {g['rows']:,} rows ({g['file_mb']} MB) in {g['kerb_s']} s = {g['kerb_rows_per_s']:,} rows/s, "
          f"peak RSS {g['kerb_peak_rss_mb']} MB; ok {g['kerb_rows_ok']:,}, bad {g['kerb_rows_bad']}, trips {g['kerb_trips']}")
    print(f"  peers (parse only): duckdb read_csv {g['duckdb_read_csv_rows_per_s']:,} rows/s "
          f"(kerb x{g['ratio_kerb_vs_duckdb']}), pandas.read_csv {g['pandas_read_csv_rows_per_s']:,} rows/s "
          f"(kerb x{g['ratio_kerb_vs_pandas']})")
    print(f"CAN decode ({c['log']}): {c['frames_read']:,} frames read, {c['frames_decoded']:,} decoded, "
          f"{c['frames_unknown']:,} unknown in {c['kerb_s']} s = {c['kerb_frames_per_s']:,} frames/s "
          f"(python-can read alone {c['python_can_read_only_frames_per_s']:,} frames/s, kerb x{c['ratio_kerb_vs_python_can_read']})")
    print(f"CAN parse + decode ({v['frames']:,} frames, read + decode only): kerb {v['kerb_frames_per_s']:,} frames/s "
          f"({v['kerb_frames_per_cpu_s']:,}/CPU-s) vs python-can + cantools per frame {v['python_can_cantools_frames_per_s']:,} "
          f"frames/s ({v['python_can_cantools_frames_per_cpu_s']:,}/CPU-s): x{v['speedup_cpu']} CPU")
    (OUT / "bench_ingest.json").write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
