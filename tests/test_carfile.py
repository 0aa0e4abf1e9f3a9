"""The signed export file as the car sees it: forgery, foreign key, rollback, expiry, binding,
caps, a fuzz of the loader, and the CLI's one-line refusals (pipeline/carfile.py, vehicle.py)."""

from __future__ import annotations

import json
import os
import random
import stat
from datetime import datetime, timedelta, timezone

import pytest

from tests.hostile import forge_all_electric, fuzz_loader, mutate, sample_export


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    from pipeline.keys import init_keys, load_private_key, load_public_key

    d = tmp_path_factory.mktemp("keys")
    a, b = init_keys(d / "a"), init_keys(d / "b")
    return {"a": a, "b": b, "sk": load_private_key(a["private_key"]), "pk": load_public_key(a["public_key"]),
            "sk_b": load_private_key(b["private_key"])}


def _load(path, keys, **kw):
    from pipeline.vehicle import VehicleSchedule

    return VehicleSchedule.load(path, keys["pk"], **kw)


def _refused(path, keys, word, **kw):
    from pipeline.vehicle import ScheduleFileError

    with pytest.raises(ScheduleFileError) as e:
        _load(path, keys, **kw)
    assert word in str(e.value), str(e.value)
    assert "\n" not in str(e.value)
    return str(e.value)


def test_keys_init_mode_no_overwrite_never_printed(keys, kerb, tmp_path):
    d = tmp_path / "k"
    cp = kerb("keys", "init", "--out-dir", str(d), "--json")
    assert cp.returncode == 0, cp.stderr
    info = json.loads(cp.stdout)
    key = (d / "kerb-signing.key").read_bytes()
    assert stat.S_IMODE(os.stat(d / "kerb-signing.key").st_mode) == 0o600
    assert b"PRIVATE KEY" in key and key.decode() not in cp.stdout + cp.stderr
    assert len(info["key_id"]) == 16 and (d / "kerb-signing.pub").is_file()
    cp = kerb("keys", "init", "--out-dir", str(d))
    assert cp.returncode == 2 and "refusing to overwrite" in cp.stderr and "Traceback" not in cp.stderr
    assert (d / "kerb-signing.key").read_bytes() == key
    os.chmod(d / "kerb-signing.key", 0o644)
    from pipeline.keys import load_private_key
    from pipeline.safeio import UnsafePathError

    with pytest.raises(UnsafePathError, match="readable by others"):
        load_private_key(d / "kerb-signing.key")


def test_signed_file_accepted_and_every_attack_refused(keys, tmp_path):
    good = sample_export(tmp_path, key=keys["sk"], version=5)
    s = _load(good, keys)
    assert s.header["version"] == 5 and s.header["key_id"] == keys["a"]["key_id"]
    reasons = {}
    forged = tmp_path / "forged.kerb"
    forged.write_bytes(forge_all_electric(good.read_bytes()))
    reasons["forged"] = _refused(forged, keys, "signature does not verify")
    reasons["other key"] = _refused(sample_export(tmp_path, key=keys["sk_b"], name="b.kerb"), keys, "another key")
    reasons["unsigned"] = _refused(sample_export(tmp_path, key=None, name="u.kerb"), keys, "unsigned")
    state = {"vehicle_id": "car1", "network_fingerprint": "osm:net-1", "version": 6, "header_sha256": "x"}
    reasons["older"] = _refused(good, keys, "older than the accepted version 6", state=state)
    reasons["same version, other content"] = _refused(good, keys, "already accepted", state=dict(state, version=5))
    old = sample_export(tmp_path, key=keys["sk"], now=datetime.now(timezone.utc) - timedelta(days=40),
                        name="old.kerb")
    reasons["expired"] = _refused(old, keys, "expired at")
    reasons["other vehicle"] = _refused(good, keys, "made for vehicle 'car1', this is 'car2'", vehicle_id="car2")
    reasons["other vehicle (state)"] = _refused(good, keys, "this is 'car3'", state=dict(state, vehicle_id="car3",
                                                                                          version=1))
    reasons["other network"] = _refused(good, keys, "made for network", network_fingerprint="osm:net-2")
    # the same file under the state it produced is accepted again (a reboot)
    _load(good, keys, state=dict(state, version=5, header_sha256=s.header["header_sha256"]))
    assert len(set(reasons.values())) == len(reasons)


@pytest.mark.parametrize("edit, word", [
    (lambda h: h.update(hours=48), "hours must be 24"),
    (lambda h: h.update(format="other"), "format"),
    (lambda h: h.update(compression="lzma"), "compression"),
    (lambda h: h.update(n_origins=99), "n_origins = 99"),
    (lambda h: h.update(payload_bytes=10 ** 12), "out of range"),
    (lambda h: h.update(uncompressed_bytes=10 ** 12), "out of range"),
    (lambda h: h.update(version=True), "wrong type"),
])
def test_header_fields_checked_even_when_rechecksummed(tmp_path, edit, word):
    from tests.hostile import join_file, split_file
    from pipeline.vehicle import ScheduleFileError, VehicleSchedule

    h, payload = split_file(sample_export(tmp_path).read_bytes())
    edit(h)
    p = tmp_path / "edit.kerb"
    p.write_bytes(_rechecksum(h, payload))
    with pytest.raises(ScheduleFileError, match=word):
        VehicleSchedule.load(p)  # no key: even kerb's own unkeyed re-read refuses these


def _rechecksum(h, payload):
    from tests.hostile import join_file
    from pipeline import carfile

    h["header_sha256"] = carfile.header_digest(h)
    return join_file(h, payload, redigest=False)


def test_nan_energies_malformed_index_deep_header(tmp_path):
    import struct
    import zlib

    from tests.hostile import join_file, split_file
    from pipeline.vehicle import ScheduleFileError, VehicleSchedule

    h, payload = split_file(sample_export(tmp_path).read_bytes())
    body = zlib.decompress(payload)
    n = int.from_bytes(body[:4], "little")
    cases = {
        "NaN or infinite": body[:4 + n] + struct.pack("<d", float("nan")) + body[4 + n + 8:],
        "malformed payload index": struct.pack("<I", 5) + b'[1,2]' + body[4 + n:],
        "malformed payload index (length": struct.pack("<I", 2 ** 31) + body[4:],
    }
    idx = json.loads(body[4:4 + n])
    idx["origins"][0] = {"a": 1}
    raw = json.dumps(idx).encode()
    cases["origins must be a list"] = struct.pack("<I", len(raw)) + raw + body[4 + n:]
    for word, b in cases.items():
        h2 = dict(h, uncompressed_bytes=len(b))
        p = tmp_path / "x.kerb"
        p.write_bytes(join_file(h2, zlib.compress(b)))
        with pytest.raises(ScheduleFileError, match=word.replace("(", r"\(")):
            VehicleSchedule.load(p)
    p.write_bytes(b"KERB-SCHEDULE\n" + b"[" * 50_000 + b"\n")
    with pytest.raises(ScheduleFileError, match="nested too deeply|not valid JSON"):
        VehicleSchedule.load(p)
    p.write_bytes(b"KERB-SCHEDULE\n" + b" " * 70_000 + b"\n")
    with pytest.raises(ScheduleFileError, match="header line longer than"):
        VehicleSchedule.load(p)
    with pytest.raises(ScheduleFileError, match="finite number"):
        VehicleSchedule.load(sample_export(tmp_path, name="ok.kerb")).x("s0", float("nan"), 3)


def test_fifo_and_huge_sparse_file_refused_unread(tmp_path):
    from pipeline.vehicle import ScheduleFileError, VehicleSchedule

    fifo = tmp_path / "fifo.kerb"
    os.mkfifo(fifo)
    with pytest.raises(ScheduleFileError, match="FIFO"):
        VehicleSchedule.load(fifo)  # would block forever on open() without O_NONBLOCK
    with pytest.raises(ScheduleFileError, match="folder"):
        VehicleSchedule.load(tmp_path)
    big = tmp_path / "sparse.kerb"
    with open(big, "wb") as f:
        f.truncate(50 * 1024 ** 3)  # 50 GB, no blocks: only a reader without a cap would try it
    with pytest.raises(ScheduleFileError, match="larger than any schedule file"):
        VehicleSchedule.load(big)


def test_fuzz_loader_accepts_nothing_and_never_crashes(keys, tmp_path):
    data = sample_export(tmp_path, key=keys["sk"], n_origins=3).read_bytes()
    n = int(os.environ.get("KERB_FUZZ_N", "300"))
    out = fuzz_loader(data, keys["pk"], tmp_path, n, seed=14)
    assert out["accepted"] == 0 and out["tracebacks"] == 0, out["crashes"][:5]
    assert out["refused"] == n and len(out["reasons"]) >= 5, out["reasons"]
    assert mutate(data, random.Random(1)) != data


def test_cli_lookup_refusals_state_and_keep_last_good(keys, kerb, tmp_path, in_process):
    
    pub = keys["a"]["public_key"]
    v2 = sample_export(tmp_path, key=keys["sk"], version=2)
    v1 = sample_export(tmp_path, key=keys["sk"], version=1)
    state = tmp_path / "car.state"
    args = ["--public-key", pub, "--state", str(state), "--segment", "s1", "--remaining-kwh", "0.02", "--hour", "3"]

    def look(path, *extra):
        return in_process("vehicle", "lookup", str(path), *args, *extra)

    cp = kerb("vehicle", "lookup", str(v2), *args, "--json")  # the real command once, in its own process
    assert cp.returncode == 0, cp.stderr
    assert json.loads(cp.stdout)["version"] == 2 and json.loads(state.read_text())["version"] == 2
    before = state.read_bytes()
    code, _, err = look(v1)
    assert code == 2 and "rollback refused" in err and err.count("\n") == 1, err
    assert state.read_bytes() == before  # refused: the car keeps the last good file and state
    assert look(v2)[0] == 0              # which still answers
    for extra, word in [(["--remaining-kwh", "nan"], "finite number"), (["--segment", "a\nb"], "control character"),
                        (["--segment", ""], "non-empty"), (["--vehicle", "car9"], "this is 'car9'")]:
        code, _, err = look(v2, *extra)
        assert code == 2 and word in err, (extra, err)
    code, _, err = in_process("vehicle", "lookup", str(v2), "--segment", "s1", "--remaining-kwh", "0.02")
    assert code == 2 and "--public-key" in err
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    code, _, err = look(fifo)
    assert code == 2 and "FIFO" in err
