"""The car runtime against ``kerb validate``'s shipped strategy on the replay's own drives
(``python -m bench car_replay``; also part of ``python -m bench car``).

1. ``kerb validate --strategies shipped --trips N --record-streams DIR`` on a copy of the Dublin
   validation history (``bench/out/val_dublin_core_seed4_t160.duckdb``, built by ``python -m
   bench validate`` / :mod:`bench.validate_setup`; ``KERB_BENCH_CAR_REPLAY_DB`` picks another):
   the held-out trips driven in SUMO with walkers under the shipped export, the budget guard on
   (validate's default safety net), each run's car streams recorded (1 Hz NMEA from libsumo's
   positions, the battery's energy feed) with the replay's decisions and the signed export.
2. Every recorded trip through ``kerb vehicle run shipped.kerb --public-key PUB --gps T.nmea
   --energy T.energy.csv --trace`` (the CLI, one process per trip), compared segment by segment
   with the replay's decisions (:mod:`pipeline.car.agreement`): x equal / within 0.05 / equal
   within the matching lag, the lag (runtime decision time − replay decision time), the split
   of every disagreement (lag, wrong segment, energy, other), the per-second mode agreement,
   energy used vs budget.

``KERB_BENCH_CAR_REPLAY_TRIPS`` = held-out trips (default 12); ``KERB_BENCH_CAR_REPLAY_REUSE=1``
compares again on the streams of the last run (the replay is ~10 min). Results:
``bench/out/bench_car_replay.json``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
OUT = HERE / "out"
WORK = OUT / "car_replay"
HISTORY = OUT / "val_dublin_core_seed4_t160.duckdb"
BUDGET = 0.22


def _kerb(*args: str, db: Path | None = None) -> subprocess.CompletedProcess:
    pre = ["--db", str(db)] if db is not None else []
    return subprocess.run([sys.executable, "-m", "cli.main", *pre, *args], capture_output=True, text=True, cwd=REPO)


def cli_lines(export, public_key, nmea, energy, budget_kwh) -> list[dict]:
    """``kerb vehicle run`` on one recorded trip (a process of its own, as on the car)."""
    cp = _kerb("vehicle", "run", str(export), "--public-key", str(public_key), "--gps", str(nmea),
               "--energy", str(energy), "--budget-kwh", str(budget_kwh), "--trace")
    if cp.returncode != 0:
        raise RuntimeError(f"kerb vehicle run {nmea}: {cp.stderr.strip()}")
    return [json.loads(line) for line in cp.stdout.splitlines() if line.strip()]


def record(db: Path, trips: int, streams: Path) -> dict:
    """``kerb validate --strategies shipped --record-streams`` on a copy of ``db``."""
    WORK.mkdir(parents=True, exist_ok=True)
    copy = WORK / "validate.duckdb"
    shutil.copyfile(db, copy)
    if streams.exists():
        shutil.rmtree(streams)
    t0 = time.perf_counter()
    cp = _kerb("--json", "validate", "--strategies", "shipped", "--trips", str(trips), "--budget-kwh", str(BUDGET),
               "--record-streams", str(streams), db=copy)
    wall = time.perf_counter() - t0
    if cp.returncode != 0:
        raise RuntimeError(f"kerb validate: {cp.stderr.strip().splitlines()[-1:]}")
    res = json.loads(cp.stdout)
    return {"wall_s": round(wall, 1), "held_out_trips": res["held_out_trips"], "runs_failed": res["runs_failed"],
            "overruns": res["overruns"].get("shipped"), "guard_cuts": res["guard_cuts"].get("shipped"),
            "recorded": res["recorded_streams"]["trips"], "budget_used": res["budget_used"].get("shipped")}


def split_wrong_segments(bad: list[dict], streams: Path) -> dict:
    """Why the runtime's prefix differed, with the database: segments it drove that have no SUMO
    mapping (so the replay, locating by SUMO edge, never saw them), and whether the replay's x is
    what the file gives on the car's prefix without them (the difference is then the mapping's)."""
    from pipeline.car.agreement import planned_x
    from pipeline.car.policy import load_policy
    from pipeline.db import connect

    man = json.loads((streams / "manifest.json").read_text())
    pol = load_policy(man["export"], man["public_key"], budget_kwh=man["budget_kwh"])
    con = connect(WORK / "validate.duckdb", read_only=True)
    try:
        mapped = {r[0] for r in con.execute("SELECT DISTINCT segment_id FROM segment_sumo").fetchall()}
    finally:
        con.close()
    out = {"not_decided": 0, "runtime_drove_unmapped": 0, "explained_by_unmapped": 0, "other": 0}
    for r in bad:
        if r["cause"] != "wrong_segment":
            continue
        if not r["decided"]:
            out["not_decided"] += 1
            continue
        unmapped = [p for p in r["prefix_extra"] if p not in mapped]
        if not unmapped:
            out["other"] += 1
            continue
        out["runtime_drove_unmapped"] += 1
        hour = time.gmtime(r["t_replay"]).tm_hour
        pre = [p for p in r["prefix_runtime"] if p not in unmapped]
        out["explained_by_unmapped"] += abs(planned_x(pol, r["segment_id"], r["left_replay"], hour, pre)
                                            - r["x_replay"]) <= 1e-6
    return out


def main() -> None:
    from pipeline.car.agreement import compare_dir

    db = Path(os.environ.get("KERB_BENCH_CAR_REPLAY_DB", HISTORY))
    if not db.exists():
        print(f"car replay: skipped ({db} absent: build it with `python -m bench validate`)")
        return
    n = int(os.environ.get("KERB_BENCH_CAR_REPLAY_TRIPS", "12"))
    streams = WORK / "streams"
    if os.environ.get("KERB_BENCH_CAR_REPLAY_REUSE") and (streams / "manifest.json").exists():
        rec = json.loads((OUT / "bench_car_replay.json").read_text())["validate"]
        print(f"reusing the streams recorded in {streams} ({rec['recorded']} trips)", flush=True)
    else:
        rec = record(db, n, streams)
        print(f"kerb validate --strategies shipped --trips {n} --record-streams: {rec['recorded']} trips recorded "
              f"in {rec['wall_s']} s (replay overruns {rec['overruns']}, guard cuts {rec['guard_cuts']})", flush=True)
    t0 = time.perf_counter()
    res = compare_dir(streams, cli_lines)
    s = res["summary"]
    print(f"kerb vehicle run on {s['trips']} trips in {time.perf_counter() - t0:.0f} s", flush=True)
    for t in res["trips"]:
        print(f"  {t['trip_id']}: {t['exact']}/{t['decisions']} x equal ({t['close']} within 0.05), "
              f"causes {t['causes']}, used {t['energy_used_kwh']:.4f} of {t['budget_kwh']} kWh")
    print(f"car replay: {s['decisions']} replay decisions on {s['trips']} trips, x equal {s['x_equal_share']:.3f}, "
          f"within 0.05 {s['x_within_0.05_share']:.3f}, equal within the matching lag "
          f"{s['x_equal_within_lag_share']:.3f}; lag median {s['lag_s_median']} s, p99 {s['lag_s_p99']} s, "
          f"max {s['lag_s_max']} s; disagreements {s['disagreements']} = {s['causes']} ({s['details']}); mode per "
          f"second equal {s['mode_agree_share']:.4f} ({s['mode_agree_moving_share']:.4f} while moving); overruns {s['overruns']} (max used/budget {s['max_used_over_budget']:.3f}), "
          f"ev answers with no energy left {s['ev_with_no_energy_left']}; the battery following the runtime's modes: "
          f"closed loop overruns {s['closed_loop_overruns']} (max used/budget "
          f"{s['closed_loop_max_used_over_budget']:.3f}), open loop {s['est_overruns_under_runtime']} (max "
          f"{s['est_max_used_over_budget_under_runtime']:.3f})")
    bad = [dict(r, trip_id=t["trip_id"]) for t in res["trips"] for r in t["rows"] if not r["exact"]]
    s["wrong_segment_split"] = split_wrong_segments(bad, streams)
    print(f"wrong segment, why: {s['wrong_segment_split']}")
    print(f"lag over the decisions with x > 0: median {s['lag_s_median_ev']} s, p99 {s['lag_s_p99_ev']} s, "
          f"|lag| > 0.5 s on {s['lag_s_over_0.5_share_ev']:.3f}")
    for r in bad[:15]:
        print(f"    {r['trip_id']} {r['segment_id']}: replay x {r['x_replay']:.4f} left {r['left_replay']:.5f} "
              f"t {r['t_replay']:.0f}; runtime x {r['x_runtime']:.4f} left {r['left_runtime']} lag {r['lag_s']} "
              f"peek {r['peek']} -> {r['cause']} ({r['detail']}); runtime prefix + {r['prefix_extra']}")
    out = {"validate": rec, "summary": s, "disagreements": bad,
           "trips": [{k: v for k, v in t.items() if k != "rows"} for t in res["trips"]]}
    (OUT / "bench_car_replay.json").write_text(json.dumps(out, indent=1, default=float) + "\n")
    print(f"-> {OUT / 'bench_car_replay.json'}")


if __name__ == "__main__":
    main()
