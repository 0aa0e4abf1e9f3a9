"""Hostile inputs, measured: the figures of issue "signed, bounded, rollback-proof schedule files".

* ``kerb vehicle lookup`` on a forged-but-rechecksummed file, a file signed with another key,
  an older version (against ``--state``), an expired file and a file for another vehicle:
  exit code and the one-line reason of each.
* A fuzz of the loader: ``KERB_FUZZ_N`` (default 5000) mutated and re-digested files loaded
  with the car's key: accepted (must be 0), refused, tracebacks (must be 0).
* Peak RSS (``/usr/bin/time -v``, each command in its own process) of ``kerb vehicle lookup``,
  ``kerb solve`` and ``kerb nightly --config`` on ``/dev/zero``, and of ``kerb ingest gps|can|obd``
  on a gzip bomb (2 MB that inflates to ``KERB_BOMB_GB`` GB without a newline), a 10^6-column
  header and a 50 MB line: each must stay <= 1 GB and end in an error line or a quarantine row.
* The same (plus a FIFO and an XML entity bomb) for ``kerb ingest density`` (segment_id CSV,
  footfall and its locations, SUMO edgeData, ``--from-osm --osm``) and the SUMO FCD and
  Parquet GPS readers, on the real Helsinki network.
* ``kerb export --out`` at the database, at a FIFO and at a planted symlink: refused, nothing replaced.
* Lookup cost with the verification counted apart: load with signature check vs without,
  the signature check alone, and the per-query time (verification happens once per load).

Run: ``python -m bench hostile`` (writes ``bench/out/bench_hostile.json``);
``KERB_HOSTILE_SECTIONS=density`` runs one section (refusals, fuzz, dev_zero, export_out,
lookup_time, ingest, density).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "bench" / "out"
KERB = [sys.executable, "-m", "cli.main"]
GB = 1024 ** 3


def _run(args: list[str], timeout: float = 900) -> dict:
    """One kerb command under /usr/bin/time -v: exit code, last stderr line, peak RSS (MB), wall s."""
    t0 = time.perf_counter()
    cp = subprocess.run(["/usr/bin/time", "-v", *KERB, *args], capture_output=True, text=True, cwd=REPO,
                        timeout=timeout, env=dict(os.environ, KERB_PROGRESS="0"))
    rss = re.search(r"Maximum resident set size \(kbytes\): (\d+)", cp.stderr)
    lines = [ln for ln in cp.stderr.splitlines() if ln.strip() and not ln.startswith("\t")
             and "Command exited with non-zero status" not in ln]
    last = lines[-1] if lines else (cp.stdout.strip().splitlines() or [""])[-1]
    return {"exit": cp.returncode, "line": last[:200],
            "traceback": "Traceback" in cp.stderr, "peak_rss_mb": round(int(rss.group(1)) / 1024, 1) if rss else None,
            "wall_s": round(time.perf_counter() - t0, 2)}


def _refusals(d: Path, keys: dict) -> dict:
    from tests.hostile import forge_all_electric, sample_export
    from pipeline.keys import init_keys, load_private_key

    sk = load_private_key(keys["private_key"])
    other = load_private_key(init_keys(d / "other")["private_key"])
    good = sample_export(d, key=sk, version=3)
    files = {"forged (re-checksummed)": d / "forged.kerb", "other key": sample_export(d, key=other, name="ok.kerb"),
             "older version": sample_export(d, key=sk, version=2, name="old.kerb"),
             "expired": sample_export(d, key=sk, version=4, now=datetime.now(timezone.utc) - timedelta(days=31),
                                      name="exp.kerb"),
             "other vehicle": sample_export(d, key=sk, vehicle="car2", version=5)}
    files["forged (re-checksummed)"].write_bytes(forge_all_electric(good.read_bytes()))
    state = d / "car.state"
    base = ["--public-key", keys["public_key"], "--state", str(state), "--segment", "s1", "--remaining-kwh", "0.01",
            "--hour", "8"]
    out = {"accept v3 (sets state)": _run(["vehicle", "lookup", str(good), *base])}
    for name, f in files.items():
        out[name] = _run(["vehicle", "lookup", str(f), *base])
    return out


def _ingest_inputs(d: Path) -> dict:
    from tests.hostile import write_gzip_bomb, write_long_line, write_wide_header

    bomb_gb = float(os.environ.get("KERB_BOMB_GB", "2.5"))
    good_gps = "time,lat,lon\n" + "".join(f"{1714557600 + i},60.17{i:03d},24.94{i:03d}\n" for i in range(200))
    good_obd = "timestamp,ecu,pid,response\n" + "".join(f"{1714557600 + i},7E0,010D,41 0D 32\n" for i in range(200))
    good_can = "".join(f"({1714557600 + i / 10:.6f}) can0 100#0102030405060708\n" for i in range(200))
    return {
        "gps": {"gzip bomb": write_gzip_bomb(d / "bomb.csv.gz", int(bomb_gb * GB), b"time,lat,lon\n"),
                "10^6-column header": write_wide_header(d / "wide.csv"),
                "50 MB line": write_long_line(d / "long.csv", good_gps.encode(), 50 << 20)},
        "obd": {"gzip bomb": write_gzip_bomb(d / "bomb_obd.csv.gz", int(bomb_gb * GB), b"timestamp,ecu,pid,response\n"),
                "10^6-column header": write_wide_header(d / "wide_obd.csv"),
                "50 MB line": write_long_line(d / "long_obd.csv", good_obd.encode(), 50 << 20)},
        "can": {"gzip bomb": write_gzip_bomb(d / "bomb.log.gz", int(bomb_gb * GB)),
                "10^6-column header": write_wide_header(d / "wide.log"),
                "50 MB line": write_long_line(d / "long.log", b"(0.0) can0 100#00\n" + good_can.encode(), 50 << 20)},
    }


def _run_ingest(db: Path, args: list[str], reason_like: str = "%") -> dict:
    """:func:`_run` of a kerb ingest command; when it exits 0 its line says what the quarantine holds."""
    import duckdb

    r = _run(["--db", str(db), "--json", *args], timeout=300)
    if r["exit"] == 0:
        con = duckdb.connect(str(db), read_only=True)
        q = con.execute("SELECT count(*), any_value(reason) FROM quarantine WHERE reason LIKE ?", [reason_like]).fetchone()
        ok = con.execute("SELECT sum(rows_ok) FROM ingested_files").fetchone()[0]
        con.close()
        r["line"] = f"ingested: {ok} rows ok, {q[0]} quarantined ({q[1]})"
    return r


def _ingest(d: Path) -> dict:
    from tests.ingest_fixtures import TEST_DBC, TEST_MAP

    dbc, smap = d / "t.dbc", d / "m.toml"
    dbc.write_text(TEST_DBC)
    smap.write_text(TEST_MAP)
    out = {}
    for kind, files in _ingest_inputs(d).items():
        for what, f in files.items():
            db = d / f"ingest_{kind}_{f.name}.duckdb"
            extra = ["--dbc", str(dbc), "--signals", str(smap)] if kind == "can" else []
            out[f"ingest {kind} / {what}"] = _run_ingest(db, ["ingest", kind, str(f), "--vehicle", "car", *extra])
    return out


ENTITY_BOMB = (b'<?xml version="1.0"?>\n<!DOCTYPE r [<!ENTITY a "aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa">'
               + b"".join(b'<!ENTITY %s "%s">' % (bytes([98 + i]), b"&%s;" % bytes([97 + i]) * 10) for i in range(9))
               + b']>\n')


def _density_inputs(d: Path, seg_ids: list[str]) -> dict:
    """Hostile files for the pedestrian-density readers, the FCD and Parquet GPS readers:
    name -> (kerb arguments, file). Gzip bombs inflate to ``KERB_BOMB_GB`` GB without a newline."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from tests.hostile import write_gzip_bomb, write_long_line, write_wide_header

    bomb = int(float(os.environ.get("KERB_BOMB_GB", "2.5")) * GB)
    csv_ok = "segment_id,hour,persons\n" + "".join(f"{seg_ids[i % len(seg_ids)]},{i % 24},{i}.5\n" for i in range(200))
    foot = "Time,Counter A,Counter B\n" + "".join(f"01/05/2023 {h:02d}:00,{h},{2 * h}\n" for h in range(24))
    locs = d / "locs.csv"
    locs.write_text("Counter Locations,Latitude,Longitude\nCounter A,60.165,24.94\nCounter B,60.17,24.945\n")
    edge = ('<meandata>\n' + "".join(f'<interval begin="{h * 3600}" end="{h * 3600 + 3600}">\n'
                                      f'<edge id="e{h}" entered="{h}"/>\n</interval>\n' for h in range(24))
            + "</meandata>\n")
    fcd = ('<?xml version="1.0"?>\n<!-- <fcd-output.geo value="true"/> -->\n<fcd-export>\n'
           + "".join(f'<timestep time="{t}">\n<vehicle id="v" x="24.94{t:03d}" y="60.17{t:03d}" speed="10"/>\n'
                     "</timestep>\n" for t in range(200)) + "</fcd-export>\n")
    fifo = d / "in.fifo.csv"
    os.mkfifo(fifo)
    osm_fifo = d / "in.fifo.osm"
    os.mkfifo(osm_fifo)
    ent_osm = d / "ent.osm"
    ent_osm.write_bytes(ENTITY_BOMB.replace(b"<!DOCTYPE r", b"<!DOCTYPE osm") + b'<osm version="0.6"><node id="1" '
                        b'lat="60.17" lon="24.94"><tag k="shop" v="&j;"/></node></osm>\n')
    ent_edge = d / "ent.xml"
    ent_edge.write_bytes(ENTITY_BOMB + b'<r><interval begin="0" end="1"><edge id="&j;"/></interval></r>\n')
    wide_pq = d / "wide.parquet"
    pq.write_table(pa.table({f"c{i}": pa.array([0.0]) for i in range(20_000)}), wide_pq)
    ff2 = d / "ff2.csv"
    ff2.write_text(foot)
    dens = ["ingest", "density"]
    return {
        "density csv / gzip bomb": ([*dens, "--format", "csv"], write_gzip_bomb(d / "dc.csv.gz", bomb, b"segment_id,hour,persons\n")),
        "density csv / 10^6-column header": ([*dens, "--format", "csv"], write_wide_header(d / "dc_wide.csv")),
        "density csv / 50 MB line": ([*dens], write_long_line(d / "dc_long.csv", csv_ok.encode(), 50 << 20)),
        "density csv / FIFO": ([*dens, "--format", "csv"], fifo),
        "footfall / gzip bomb": ([*dens, "--format", "footfall", "--locations", str(locs)],
                                 write_gzip_bomb(d / "ff.csv.gz", bomb, b"Time,Counter A\n")),
        "footfall / 10^6-column header": ([*dens, "--format", "footfall", "--locations", str(locs)],
                                          write_wide_header(d / "ff_wide.csv")),
        "footfall / 50 MB line": ([*dens, "--locations", str(locs)], write_long_line(d / "ff_long.csv", foot.encode(), 50 << 20)),
        "footfall locations / 50 MB line": ([*dens, "--locations", str(write_long_line(
            d / "locs_long.csv", locs.read_bytes(), 50 << 20))], ff2),
        "edgedata / gzip bomb": ([*dens, "--format", "edgedata"], write_gzip_bomb(d / "ed.xml.gz", bomb, b'<meandata><interval begin="0" end="1"><edge id="')),
        "edgedata / 50 MB line": ([*dens], write_long_line(d / "ed_long.xml", edge.encode(), 50 << 20)),
        "edgedata / entity bomb": ([*dens, "--format", "edgedata"], ent_edge),
        "osm proxy / gzip bomb": ([*dens, "--from-osm", "--osm"], write_gzip_bomb(d / "bomb.osm.gz", bomb, b'<osm version="0.6"><node id="1" lat="')),
        "osm proxy / entity bomb": ([*dens, "--from-osm", "--osm"], ent_osm),
        "osm proxy / FIFO": ([*dens, "--from-osm", "--osm"], osm_fifo),
        "gps fcd / gzip bomb": (["ingest", "gps", "--vehicle", "car"], write_gzip_bomb(d / "f.xml.gz", bomb, fcd.encode()[:90])),
        "gps fcd / 50 MB line": (["ingest", "gps", "--vehicle", "car"], write_long_line(d / "f_long.xml", fcd.encode(), 50 << 20)),
        "gps parquet / 20,000 columns": (["ingest", "gps", "--vehicle", "car"], wide_pq),
    }


def _density(d: Path) -> dict:
    """Peak RSS and outcome of the density, FCD and Parquet readers on their hostile files."""
    import shutil

    import pyrosm

    from pipeline.db import connect
    from pipeline.network import build_network

    net = d / "dens_net.duckdb"
    con = connect(net)
    build_network(con, Path(pyrosm.get_data("helsinki_pbf")), max_segment_m=100.0)
    seg_ids = [r[0] for r in con.execute("SELECT segment_id FROM segments ORDER BY segment_id LIMIT 50").fetchall()]
    con.close()
    out = {}
    for k, (what, (args, f)) in enumerate(_density_inputs(d, seg_ids).items()):
        db = d / f"dens_{k}.duckdb"
        shutil.copyfile(net, db)
        if args[-1] == "--osm":
            args = [*args, str(f)]
        else:
            args = [*args[:2], str(f), *args[2:]]
        out[what] = _run_ingest(db, args, "line longer%")
        db.unlink()
    return out


def _dev_zero(d: Path, keys: dict) -> dict:
    if not os.path.exists("/dev/zero"):
        return {}
    return {
        "vehicle lookup /dev/zero": _run(["vehicle", "lookup", "/dev/zero", "--public-key", keys["public_key"],
                                          "--segment", "s1", "--remaining-kwh", "1"]),
        "solve /dev/zero": _run(["solve", "/dev/zero"]),
        "nightly --config /dev/zero": _run(["--db", str(d / "n.duckdb"), "nightly", "--config", "/dev/zero"]),
    }


def _export_out(d: Path, keys: dict) -> dict:
    from pipeline.db import connect
    from pipeline.plan.stage import plan
    from tests.plan_fixtures import fill_tables

    db = d / "exp.duckdb"
    con = connect(db)
    fill_tables(con)
    plan(con, "v1", "expected")
    con.close()
    fifo, victim, link = d / "out.fifo", d / "victim.txt", d / "link.kerb"
    os.mkfifo(fifo)
    victim.write_text("precious\n")
    link.symlink_to(victim)
    before = (db.stat().st_size, db.stat().st_mtime_ns)
    out = {}
    for name, target in (("the database", db), ("a FIFO", fifo), ("a planted symlink", link)):
        r = _run(["--db", str(db), "export", "--vehicle", "v1", "--out", str(target), "--key", keys["private_key"]])
        out[f"export --out {name}"] = r
    out["nothing replaced"] = bool(fifo.is_fifo() and link.is_symlink() and victim.read_text() == "precious\n"
                                   and (db.stat().st_size, db.stat().st_mtime_ns) == before)
    return out


def _lookup_time(d: Path, keys: dict) -> dict:
    import random

    from pipeline import carfile
    from pipeline.keys import load_private_key, load_public_key
    from pipeline.vehicle import VehicleSchedule
    from tests.hostile import sample_export

    pk = load_public_key(keys["public_key"])
    f = sample_export(d, key=load_private_key(keys["private_key"]), n_origins=2000, name="big.kerb")

    def best(fn, n=20):
        ts = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return min(ts)

    with open(f, "rb") as fh:
        h = carfile.read_header(fh, f)
    signed = carfile._signed_bytes(h)
    import base64

    sig = base64.b64decode(h["signature"])
    s = VehicleSchedule.load(f, pk)
    rng = random.Random(0)
    qs = [(f"s{rng.randrange(2000)}", rng.uniform(0, 0.1), rng.randrange(24)) for _ in range(100_000)]
    t0 = time.perf_counter()
    for seg, e, hr in qs:
        s.x(seg, e, hr)
    per_q = (time.perf_counter() - t0) / len(qs)
    return {"file_bytes": f.stat().st_size, "origins": 2000,
            "load_verified_ms": round(best(lambda: VehicleSchedule.load(f, pk)) * 1e3, 2),
            "load_unverified_ms": round(best(lambda: VehicleSchedule.load(f)) * 1e3, 2),
            "signature_check_ms": round(best(lambda: pk.verify(sig, signed), 200) * 1e3, 3),
            "query_us": round(per_q * 1e6, 3), "verifications_per_load": 1, "verifications_per_query": 0}


def main() -> None:
    from tests.hostile import fuzz_loader, sample_export
    from pipeline.keys import init_keys, load_private_key, load_public_key

    res: dict = {}
    # KERB_HOSTILE_SECTIONS=density,ingest runs only those sections (all by default)
    want = set(filter(None, os.environ.get("KERB_HOSTILE_SECTIONS", "").split(",")))
    on = lambda name: not want or name in want  # noqa: E731
    with tempfile.TemporaryDirectory(prefix="kerb-hostile-") as tmp:
        d = Path(tmp)
        keys = init_keys(d / "keys")
        if on("refusals"):
            res["refusals"] = _refusals(d, keys)
        if on("fuzz"):
            n = int(os.environ.get("KERB_FUZZ_N", "5000"))
            data = sample_export(d, key=load_private_key(keys["private_key"]), n_origins=3, name="fz.kerb").read_bytes()
            t0 = time.perf_counter()
            fz = fuzz_loader(data, load_public_key(keys["public_key"]), d, n, seed=2026)
            fz["seconds"] = round(time.perf_counter() - t0, 1)
            fz["top_reasons"] = dict(sorted(fz.pop("reasons").items(), key=lambda kv: -kv[1])[:12])
            res["fuzz"] = fz
        for name, fn in (("dev_zero", _dev_zero), ("export_out", _export_out), ("lookup_time", _lookup_time)):
            if on(name):
                res[name] = fn(d, keys)
        if on("ingest"):
            res["ingest"] = _ingest(d)
        if on("density"):
            res["density"] = _density(d)
    for section, rows in res.items():
        print(f"\n-- {section}")
        for k, v in rows.items():
            if isinstance(v, dict) and "exit" in v:
                print(f"  {k:<34} exit {v['exit']}  peak {v['peak_rss_mb']} MB  {v['wall_s']} s  "
                      f"{'TRACEBACK ' if v['traceback'] else ''}{v['line']}")
            else:
                print(f"  {k:<34} {v}")
    rss = [v["peak_rss_mb"] for s in ("dev_zero", "ingest", "density") for v in res.get(s, {}).values()
           if v.get("peak_rss_mb")]
    tb = sum(v.get("traceback", False) for s in ("dev_zero", "ingest", "density") for v in res.get(s, {}).values())
    print(f"\nmax peak RSS of the hostile runs: {max(rss) if rss else '?'} MB (goal <= 1024 MB), {tb} tracebacks")
    if "fuzz" in res:
        print(f"fuzz: {res['fuzz']['accepted']} accepted, {res['fuzz']['tracebacks']} tracebacks of {res['fuzz']['files']}")
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "bench_hostile.json").write_text(json.dumps(res, indent=2, default=str))


if __name__ == "__main__":
    main()
