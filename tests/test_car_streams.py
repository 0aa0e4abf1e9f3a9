"""The car's input readers: NMEA 0183 (pynmea2), gpsd JSON, kerb's GPS CSV, a FIFO, a pyserial port,
and the battery energy from CAN frames (python-can + cantools, V·I) or a plain feed."""

from __future__ import annotations

import gzip
import io
import itertools
import os
import threading

import numpy as np
import pandas as pd
import pytest

from tests.car_fixtures import OBD_PIDS, obd_poll_lines
from tests.support import shared_path

T0 = 1767614276.0  # 2026-01-05T11:57:56Z


def _track(n=30):
    return [(T0 + k, 60.1657 + 1e-4 * k, 24.9455 - 2e-4 * k, 8.0 + 0.1 * k) for k in range(n)]


def test_nmea_round_trip_and_bad_sentences():
    from pipeline.car.streams import StreamStats, nmea_lines, read_fixes

    lines = list(nmea_lines(_track()))
    # A cut sentence at start-up, a bad checksum, a sentence type we do not use, a void RMC.
    bad = ["$GPRMC,1157", lines[1][:-6] + "*00\r\n", "$GPGSV,3,1,11,01,40,083,46*7C\r\n",
           "$GPRMC,115800.00,V,,,,,,,050126,,,N*7E\r\n"]
    stats = StreamStats()
    fixes = list(read_fixes(bad + lines, stats))
    assert stats.format == "nmea" and len(fixes) == 30
    assert stats.skipped >= 2 and "line 1" in stats.first_problem
    for f, (t, la, lo, v) in zip(fixes, _track()):
        assert f.t == pytest.approx(t, abs=1e-6)
        assert f.lat == pytest.approx(la, abs=3e-6) and f.lon == pytest.approx(lo, abs=3e-6)  # 1e-4 minute
        assert f.speed_ms == pytest.approx(v, abs=0.01)


def test_nmea_gga_only_stream_and_midnight():
    from pipeline.car.streams import nmea_lines, read_fixes

    gga = [s for s in nmea_lines(_track(6)) if "GGA" in s]
    fixes = list(read_fixes(gga))
    assert len(fixes) == 4  # the first two GGAs wait for an RMC that never comes
    assert all(f.speed_ms is None for f in fixes)
    assert np.allclose(np.diff([f.t for f in fixes]), 1.0)
    late = [(T0 - 11 * 3600 - 57 * 60 - 56 + 86400 - 1 + k, 60.0, 25.0, 1.0) for k in range(3)]  # 23:59:59 ...
    ts = [f.t for f in read_fixes(list(nmea_lines(late)))]
    assert np.allclose(np.diff(ts), 1.0)


def test_gpsd_json_and_csv():
    from pipeline.car.streams import StreamStats, read_fixes

    gpsd = ['{"class":"VERSION","release":"3.25"}\n', '{"class":"SKY","satellites":[]}\n',
            '{"class":"TPV","mode":1,"time":"2026-01-05T11:57:56.000Z"}\n',
            '{"class":"TPV","mode":3,"time":"2026-01-05T11:57:57.000Z","lat":60.1,"lon":24.9,"speed":4.5}\n',
            'not json\n']
    st = StreamStats()
    fx = list(read_fixes(gpsd, st))
    assert st.format == "gpsd" and len(fx) == 1 and fx[0].t == T0 + 1 and fx[0].speed_ms == 4.5
    assert st.skipped == 2
    csv = ("vehicle_id,t,lat,lon,speed_kmh\ncar,2026-01-05T11:57:56.000Z,60.1,24.9,36.0\n"
           "car,oops,60.1,24.9,1\ncar,2026-01-05T11:57:57.500Z,0,0,1\ncar,1767614278.5,60.2,24.8,\n")
    st = StreamStats()
    fx = list(read_fixes(io.StringIO(csv), st))
    assert st.format == "csv" and [f.t for f in fx] == [T0, T0 + 2.5]
    assert fx[0].speed_ms == pytest.approx(10.0) and fx[1].speed_ms is None and st.skipped == 2


def test_fifo_is_live_and_read_to_the_end(tmp_path):
    from pipeline.car.streams import is_live, nmea_lines, open_lines, read_fixes

    fifo = tmp_path / "gps.fifo"
    os.mkfifo(fifo)
    text = "".join(nmea_lines(_track(10)))

    def writer():
        with open(fifo, "w") as f:
            for line in text.splitlines(keepends=True):
                f.write(line)
                f.flush()

    th = threading.Thread(target=writer, daemon=True)
    th.start()
    assert is_live(str(fifo)) and not is_live(str(tmp_path))
    fixes = list(read_fixes(open_lines(str(fifo))))
    th.join(5)
    assert len(fixes) == 10


def test_pyserial_loop_port():
    """A pyserial ``loop://`` port (what is written is read back): the serial reader, no device."""
    import serial

    from pipeline.car.streams import nmea_lines, port_lines, read_fixes

    port = serial.serial_for_url("loop://", timeout=0.2)
    port.write("".join(nmea_lines(_track(5))).encode())
    fixes = list(itertools.islice(read_fixes(port_lines(port)), 5))
    assert [round(f.t) for f in fixes] == [round(T0) + k for k in range(5)]
    port.close()


def test_open_lines_errors(tmp_path):
    from pipeline.car.streams import SourceError, open_lines

    with pytest.raises(SourceError, match="cannot open"):
        open_lines(str(tmp_path / "missing.nmea"))
    with pytest.raises(SourceError, match="folder"):
        open_lines(str(tmp_path))
    with pytest.raises(SourceError, match="loopback"):
        open_lines("socket://192.0.2.1:2947")


def _steps(n=600, dt=1.0):
    rng = np.random.default_rng(3)
    power_kw = np.clip(rng.normal(8.0, 6.0, n), -10.0, 30.0)
    return pd.DataFrame({"t": T0 + dt * np.arange(1, n + 1), "elec_wh": power_kw * 1000 * dt / 3600,
                         "soc": np.linspace(0.6, 0.5, n), "fuel_mg": np.zeros(n), "speed_ms": np.full(n, 10.0)})


def test_can_energy_integrates_v_times_i(tmp_path):
    """Frames encoded with kerb's DBC by the simulator's bus model: ∫V·I dt equals the steps' energy."""
    from pipeline.car.energy import CanEnergy
    from pipeline.simulate.can import DBC_PATH, SIGNALS_PATH, load_dbc, trip_frames, write_candump

    steps = _steps()
    log = tmp_path / "bus.log"
    write_candump(log, trip_frames(steps, 1.0, np.random.default_rng(0), load_dbc()))
    ce = CanEnergy(DBC_PATH, SIGNALS_PATH)
    rd = list(ce.readings(open(log)))
    used = [r.used_kwh for r in rd if r.used_kwh is not None]
    want = steps["elec_wh"].sum() / 1000.0
    assert ce.missing == "" and ce.battery_frames > 5000
    assert used[-1] == pytest.approx(want, rel=0.01)
    assert any(r.speed_ms == pytest.approx(10.0, abs=0.01) for r in rd)
    # A malformed line and a frame the DBC cannot decode are counted, not raised.
    lines = open(log).read().splitlines()
    mixed = lines[:50] + ["garbage", "(1767614276.5) can0 3B0#01"] + lines[50:100]
    list(ce.readings(mixed))
    assert ce.bad >= 2


def test_real_rav4_bus_has_no_battery_signal():
    """comma2k19's RAV4 log with its DBC: speed decodes, but there is no pack current/voltage."""
    from pipeline.car.energy import CanEnergy

    log = shared_path("data", "can", "comma2k19_rav4_2018-08-02_seg40.candump.log.gz")
    dbc = shared_path("data", "can", "toyota_new_mc_pt.dbc")
    ce = CanEnergy(dbc)
    assert "hv_current_a" in ce.missing and "hv_voltage_v" in ce.missing
    with gzip.open(log, "rt") as f:
        rd = list(ce.readings(itertools.islice(f, 20000)))
    speeds = [r.speed_ms for r in rd if r.speed_ms is not None]
    assert len(speeds) > 100 and all(r.used_kwh is None for r in rd)
    # The same seconds seen by the car's u-blox receiver (same clock): the same speed.
    gnss = pd.read_csv(shared_path("data", "can", "comma2k19_rav4_2018-08-02_seg40.gnss.csv"))
    span = gnss[(gnss["unix_time_s"] >= rd[0].t) & (gnss["unix_time_s"] <= rd[-1].t)]
    assert len(span) > 10
    assert np.median(speeds) == pytest.approx(span["speed_mps"].median(), rel=0.1)


def test_energy_feed():
    from pipeline.car.energy import feed_readings

    rd = list(feed_readings(["t,energy_used_kwh\n", f"{T0},0.01\n", "x,1\n", "2026-01-05T11:57:57Z,0.02\n"]))
    assert [(r.t, r.used_kwh) for r in rd] == [(T0, 0.01), (T0 + 1, 0.02)]
    with pytest.raises(ValueError, match="energy_used_kwh"):
        list(feed_readings(["t,kwh\n"]))


def test_candump_split_matches_python_can(tmp_path):
    """The car's own candump split gives python-can's frames (time, channel, id, data) for the
    messages it reads, leaves out remote and error frames, reads an FD line, and the runtime's
    battery-only decoding (speed=False) integrates the same energy."""
    import can

    from pipeline.car.energy import CanEnergy, _frames
    from pipeline.simulate.can import DBC_PATH, SIGNALS_PATH, load_dbc, trip_frames, write_candump

    log = tmp_path / "bus.log"
    write_candump(log, trip_frames(_steps(120), 1.0, np.random.default_rng(1), load_dbc()))
    lines = open(log).read().splitlines()
    battery = next(s for s in lines if " 3B0#" in s)
    ts = float(battery[1:battery.index(")")])
    extra = [f"({ts:.6f}) can0 3B0#R", f"({ts:.6f}) can0 200003B0#0000000000000000",  # remote, error frame
             f"({ts:.6f}) can1 3B0##1" + battery.split("#")[1]]                       # CAN FD
    ce = CanEnergy(DBC_PATH, SIGNALS_PATH)
    mine = list(_frames(lines[:400] + extra, ce))
    ref = [(m.timestamp, str(m.channel), (m.arbitration_id, m.is_extended_id), bytes(m.data))
           for m in can.CanutilsLogReader(io.StringIO("\n".join(lines[:400] + extra) + "\n"))
           if not (m.is_error_frame or m.is_remote_frame) and (m.arbitration_id, m.is_extended_id) in ce._ids]
    assert len(mine) > 100 and mine == ref and mine[-1][1] == "can1"
    full = [r.used_kwh for r in CanEnergy(DBC_PATH, SIGNALS_PATH).readings(lines) if r.used_kwh is not None]
    lean = list(CanEnergy(DBC_PATH, SIGNALS_PATH, speed=False).readings(lines))
    assert all(r.speed_ms is None for r in lean) and [r.used_kwh for r in lean] == full


def test_obd_energy_integrates_polled_v_times_i(tmp_path):
    """Polled pack current and voltage decoded by kerb's PID equations: ∫V·I dt as the trapezoid of
    the polls; unreadable rows counted with the first reason, other PIDs ignored, a gap not integrated."""
    from pipeline.car.obd import ObdEnergy

    pids = tmp_path / "pids.csv"
    pids.write_text(OBD_PIDS)
    # 10 A at 200 V discharging for 60 s (polls every 0.5 s), then 4 A of regeneration for 30 s.
    samples = [(T0 + 0.5 * k, 10.0 if k <= 120 else -4.0, 200.0) for k in range(181)]
    lines = obd_poll_lines(samples)
    lines[5:5] = [f"{T0 + 2.1:.3f},7E0,010C,1A F8", "not-a-time,7E2,2198,80 64", f"{T0 + 2.2:.3f},7E2,2198,zz",
                  f"{T0 + 2.3:.3f},7E2,2198,80"]
    ob = ObdEnergy(pids)
    rd = list(ob.readings(lines))
    # The trapezoid across the step from +10 A to -4 A: half an interval of each.
    want = (200 * 10 * 60.25 - 200 * 4 * 29.75) / 3.6e6
    assert ob.missing == "" and len(rd) == 181 and rd[-1].used_kwh == pytest.approx(want, rel=1e-3)
    assert ob.bad == 3 and "unparseable time" in ob.first_problem and "row 7" in ob.first_problem
    # A 60 s silence of the dongle is not integrated (the runtime sees stale energy meanwhile).
    gap = samples[:10] + [(t + 60, i, v) for t, i, v in samples[10:]]
    assert list(ob.readings(obd_poll_lines(gap)))[-1].used_kwh == pytest.approx(rd[-1].used_kwh - 200 * 10 * 0.5 / 3.6e6,
                                                                               rel=1e-3)
    only_rpm = tmp_path / "rpm.csv"
    only_rpm.write_text(OBD_PIDS.splitlines()[0] + "\n" + OBD_PIDS.splitlines()[3] + "\n")
    assert "hv_current_a" in ObdEnergy(only_rpm).missing
    with pytest.raises(ValueError, match="OBD log needs time, header, pid"):
        list(ob.readings(["when,ecu,x\n", "1,7E2,2198\n"]))


def test_obd_energy_with_the_prius_gen3_table():
    """The real Prius Gen III table (../shared): its current and voltage PIDs drive the integration."""
    from pipeline.car.obd import ObdEnergy

    ob = ObdEnergy(shared_path("data", "can", "prius_gen3_obd_pids.csv"))
    rd = list(ob.readings(obd_poll_lines([(T0 + k, 20.0, 201.5) for k in range(61)])))
    assert ob.missing == "" and ob.bad == 0
    assert rd[-1].used_kwh == pytest.approx(20.0 * 201.5 * 60 / 3.6e6, rel=1e-3)
