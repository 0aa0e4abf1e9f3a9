"""OBD-II: the safe PID equation evaluator, the Prius table, polled log ingest."""

from __future__ import annotations

import pytest

from pipeline.db import connect
from pipeline.errors import KerbError
from pipeline.ingest.obd.read import load_pid_table, standard_table
from pipeline.ingest.obd.stage import ingest_obd
from pipeline.ingest.obd.pid_expr import EquationError, compile_equation
from tests.ingest_fixtures import iso, T0
from tests.support import shared_path


@pytest.mark.parametrize("text,data,expected", [
    ("A * 32 / 25", [100], 128.0),
    ("(A*256+B)/100-327.68", [0x80, 0x64], 1.0),
    ("(A * 256 + B) / 100 - 327.68", [0x7F, 0xFF], -0.01),
    ("{A:7}", [0x80], 1.0),
    ("{A:0}", [0xFE], 0.0),
    ("{B:5} + {B:4}", [0, 0x30], 2.0),
    ("(AA * 256 + AB) * 79.99 / 65535", list(range(26)) + [0x33, 0x33], 0x3333 * 79.99 / 65535),
    ("-A + 2 ** 3 - B // 2 + B % 3", [1, 7], -1 + 8 - 3 + 1),
    ("A", [0], 0.0),
])
def test_equations(text, data, expected):
    assert compile_equation(text)(bytes(data)) == pytest.approx(expected)


@pytest.mark.parametrize("evil", [
    '__import__("os").system("touch /tmp/kerb_pwned")',
    "open('/etc/passwd').read()",
    "A.__class__.__bases__",
    "().__class__",
    "[c for c in ().__class__.__base__.__subclasses__()]",
    "lambda: 0",
    "A if B else C",
    "A < B",
    "'x' * 10",
    "globals()",
    "9 ** 9 ** 9",
    "A; B",
    "A = 1",
    "_bit_A_7",
    "ABCDEFG",
    "{A:9}",
    "x" * 300,
])
def test_malicious_equations_refused(evil):
    with pytest.raises(EquationError):
        compile_equation(evil)(bytes(range(30)))


def test_short_response_and_zero_division():
    with pytest.raises(EquationError, match="reads byte 2"):
        compile_equation("A * 256 + B")(b"\x01")
    with pytest.raises(EquationError, match="division by zero"):
        compile_equation("A / B")(b"\x01\x00")


def test_prius_table_soc_current_voltage():
    table = load_pid_table(shared_path("data", "can", "prius_gen3_obd_pids.csv"))
    assert len(table.defs) > 200 and {r[1] for r in table.refused} == {"Model Code", "Eng Code", "ECU Code"}
    soc = table.find("7E2:SoC")
    assert soc.mode_pid == "015B" and soc.equation(bytes([153])) == pytest.approx(60.0)  # 153 * 20 / 51
    cur = table.find("7E2:Bty Curr")
    assert cur.equation(bytes([0x80, 0x64])) == pytest.approx(1.0)       # discharge 1 A
    assert cur.equation(bytes([0x7D, 0x00])) == pytest.approx(-7.68)     # 32000/100 - 327.68 (charging)
    vl = table.find("7E2:VLB")
    assert vl.equation(bytes([0, 0, 0, 0, 0, 0x01, 0x9A])) == pytest.approx(205.0)  # (1*256+154)/2
    blocks = [d for d in table.lookup("7E2", "2181") if d.short.startswith("V") and d.short[1:].isdigit()]
    raw = bytes([0x33, 0x33] * 14)                                          # every block 15.998 V
    pack = sum(d.equation(raw) for d in blocks)
    assert len(blocks) == 14 and pack == pytest.approx(14 * 0x3333 * 79.99 / 65535)


def test_obd_log_ingest_prius(tmp_db, tmp_path):
    pids = shared_path("data", "can", "prius_gen3_obd_pids.csv")
    cur_ok = "80 64 A0 50 10 20 30 40"       # 1 A, -14 kW, -24 kW? (range), ...
    lines = ["time,header,pid,data"]
    for s in range(10):
        lines.append(f"{iso(T0 + s + 0.1)},7E2,015B,{153 + s:02X}")
        lines.append(f"{iso(T0 + s + 0.3)},7E2,2174,3C 3C 3C 3C 00 01 9A 02 00")
        lines.append(f"{iso(T0 + s + 0.5)},7E2,2198,{cur_ok}")
    lines += [f"{iso(T0 + 11)},7E2,2198,80", f"{iso(T0 + 12)},7E2,ABCD,01", "not-a-time,7E2,015B,99",
              f"{iso(T0 + 13)},7E2,015B,zz"]
    log = tmp_path / "prius.csv"
    log.write_text("\n".join(lines) + "\n")
    con = connect(tmp_db)
    out = ingest_obd(con, [log], vehicle="prius", pids=pids)
    assert out["rows_unknown_pid"] == 1
    assert out["rows_ok"] + out["rows_bad"] + out["rows_unknown_pid"] == len(lines) - 1
    reasons = [r[0] for r in con.execute("SELECT reason FROM quarantine ORDER BY row_number").fetchall()]
    assert any("reads byte 3 but the response has 1" in r for r in reasons)
    assert any("unparseable time" in r for r in reasons) and any("not hex" in r for r in reasons)
    sig = con.execute("SELECT count(*), min(soc_pct), max(soc_pct), avg(hv_voltage_v), avg(hv_current_a), "
                      "avg(hv_power_kw) FROM can_signals WHERE source = 'obd'").fetchone()
    assert sig[0] >= 9 and 60 <= sig[1] < sig[2] <= 64
    assert sig[3] == pytest.approx(205.0) and sig[4] == pytest.approx(1.0) and sig[5] == pytest.approx(0.205)
    again = ingest_obd(con, [log], vehicle="prius", pids=pids)
    assert again["files_skipped_as_already_ingested"] == 1
    con.close()


def test_obd_standard_pids_with_full_responses(tmp_db, tmp_path):
    log = tmp_path / "elm.csv"
    log.write_text("timestamp,ecu,pid,response\n"
                   f"{T0},7E0,010C,41 0C 1A F8\n{T0 + 0.5},7E0,010D,41 0D 32\n"
                   f"{T0 + 1},7E0,010C,7F 01 12\n{T0 + 1.5},7E0,010D,41 0C 32\n")
    con = connect(tmp_db)
    out = ingest_obd(con, [log], vehicle="car")
    assert (out["rows_ok"], out["rows_bad"]) == (2, 2)
    vals = dict(con.execute("SELECT short_name, value FROM obd_values").fetchall())
    assert vals == {"RPM": pytest.approx(1726.0), "Speed": 50.0}
    reasons = sorted(r[0] for r in con.execute("SELECT reason FROM quarantine").fetchall())
    assert reasons[0].startswith("negative response to 010C (NRC 0x12)") and "does not echo" in reasons[1]
    with pytest.raises(KerbError, match="needs time, header, pid"):
        bad = tmp_path / "bad.csv"
        bad.write_text("a,b\n1,2\n")
        ingest_obd(con, [bad], vehicle="car")
    con.close()
    assert standard_table().find("RPM").mode_pid == "010C"
