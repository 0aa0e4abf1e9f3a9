"""The numpy candump parser and vectorised DBC decoder give exactly what python-can + cantools give.

Reference = the session-1 path: python-can reads the log frame by frame, cantools decodes each
frame. Compared field by field (counts, quarantine rows, failures) and bit for bit (samples):
on the real RAV4 log (every signal of its DBC), on fuzzed DBCs x fuzzed frames, and on fuzzed
candump lines (blank, broken, remote, CAN FD, error frames, odd spacing, CR line ends).
"""

from __future__ import annotations

import gzip
import io
import random

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.ingest.can.read import Decoded, decode_frames, iter_frames, load_dbc, read_frames
from pipeline.ingest.can.candump import parse_candump
from pipeline.ingest.can.decode import frames_from_messages
from pipeline.ingest.signals import SignalMap
from tests.can_reference import reference_decode
from tests.support import shared_path


def assert_same(ref: Decoded, new: Decoded) -> None:
    for k in ("frames_read", "frames_decoded", "frames_unknown", "frames_failed", "frames_other_channel", "failures"):
        assert getattr(ref, k) == getattr(new, k), k
    assert ref.samples.keys() == new.samples.keys()
    for q, (t, v) in ref.samples.items():
        t2, v2 = new.samples[q]
        assert t.shape == t2.shape and v.shape == v2.shape, q
        assert np.array_equal(t.view(np.int64), t2.view(np.int64)), f"{q}: times differ"
        assert np.array_equal(v.view(np.int64), v2.view(np.int64)), f"{q}: values differ"


def all_signals(db, channels=None, offset=0.0) -> SignalMap:
    return SignalMap({f"{m.name}.{s.name}": (m.name, s.name) for m in db.messages for s in m.signals},
                     channels=channels, time_offset_s=offset)


def both_ways(raw: bytes, db, smap, suffix=".log"):
    """(reference Decoded, reference bad rows), (new Decoded, new bad rows)."""
    rbad, nbad = [], []
    ref = reference_decode(iter_frames(io.BytesIO(raw), suffix, rbad), db, smap)
    new = decode_frames(read_frames(io.BytesIO(raw), suffix, nbad), db, smap)
    return (ref, rbad), (new, nbad)


@pytest.mark.parametrize("channels", [None, ("can0",)])
def test_rav4_log_every_signal_bit_identical(channels):
    log = shared_path("data", "can", "comma2k19_rav4_2018-08-02_seg40.candump.log.gz")
    db = load_dbc(shared_path("data", "can", "toyota_new_mc_pt.dbc"))
    raw = log.read_bytes()
    assert parse_candump(gzip.decompress(raw), []) is not None  # the real log takes the fast path
    smap = all_signals(db, channels, offset=0.25)
    (ref, rbad), (new, nbad) = both_ways(raw, db, smap)
    assert rbad == nbad == []
    assert_same(ref, new)
    assert ref.frames_read == 98800 and ref.frames_decoded == (42583 if channels is None else 38983)
    assert sum(len(t) for t, _ in new.samples.values()) > 100_000  # decoded samples compared


# -- fuzzed DBCs x fuzzed frames ---------------------------------------------------------------
MUX_DBC = """VERSION ""
BS_:
BU_: X
BO_ 300 MUXED: 8 X
 SG_ SEL M : 0|8@1+ (1,0) [0|255] "" X
 SG_ A m1 : 8|16@1- (0.5,-3) [0|0] "" X
 SG_ B m2 : 8|12@0+ (2,1) [0|0] "" X
BO_ 301 FLOATY: 8 X
 SG_ F : 0|32@1- (1,0) [0|0] "" X
 SG_ I : 32|16@1+ (3,0) [0|0] "" X
SIG_VALTYPE_ 301 F : 1;
"""


def random_db(rng: random.Random):
    import cantools
    from cantools.database.can import Message, Signal
    from cantools.database.conversion import BaseConversion

    msgs = []
    for k in range(rng.randint(1, 6)):
        length = rng.randint(1, 8)
        sigs = []
        for j in range(rng.randint(1, 5)):
            n = rng.choice([1, 2, 7, 8, 12, 16, 24, 31, 32, 40, 52, 62, 63, 64][: 8 * length]) if length < 8 else \
                rng.choice([1, 2, 7, 8, 12, 16, 24, 31, 32, 40, 52, 62, 63, 64])
            n = min(n, 8 * length)
            p = rng.randint(0, 8 * length - n)  # position in network (big-endian) bit order
            order = rng.choice(["little_endian", "big_endian"])
            start = p if order == "little_endian" else 8 * (p // 8) + 7 - p % 8
            if order == "little_endian":
                start = rng.randint(0, 8 * length - n)
            scale = rng.choice([1, 2, -3, 0.01, 0.5, -0.25, 1e-3, 0.1, 7.0])
            offset = rng.choice([0, 5, -40, 0.0, -1.5, 0.3, 1e6])
            choices = {0: "zero", 1: "one"} if rng.random() < 0.2 else None
            sigs.append(Signal(f"S{j}", start, n, order, rng.random() < 0.5,
                               conversion=BaseConversion.factory(scale, offset, choices)))
        msgs.append(Message(0x100 + 7 * k + rng.randint(0, 3) * 0x100, f"M{k}", length, sigs, strict=False))
    # One message of non-overlapping signals (one byte order), so the vector path always runs.
    order, p, sigs = rng.choice(["little_endian", "big_endian"]), 0, []
    while p < 64:
        n = min(rng.choice([1, 3, 8, 11, 16, 20]), 64 - p)
        start = p if order == "little_endian" else 8 * (p // 8) + 7 - p % 8
        sigs.append(Signal(f"Q{p}", start, n, order, rng.random() < 0.5,
                           conversion=BaseConversion.factory(rng.choice([1, 0.1, -2, 0.05]), rng.choice([0, -7, 2.5]))))
        p += n
    msgs.append(Message(0x600, "SEQ", 8, sigs, strict=False))
    extra = cantools.database.load_string(MUX_DBC, "dbc", strict=False)
    return cantools.database.Database(msgs + list(extra.messages), strict=False)


def random_log(rng: random.Random, db, n: int) -> bytes:
    ids = [m.frame_id for m in db.messages] + [0x7FF, 0x1]
    lines = []
    t = 1_700_000_000.0 + rng.random()
    for _ in range(n):
        t += rng.random() * 0.01
        fid = rng.choice(ids)
        m = next((m for m in db.messages if m.frame_id == fid), None)
        dlc = m.length if m is not None and rng.random() < 0.85 else rng.randint(0, 8)
        data = bytes(rng.getrandbits(8) for _ in range(dlc))
        if m is not None and m.name == "MUXED" and dlc:
            data = bytes([rng.choice([1, 2, 3])]) + data[1:]
        chan = rng.choice(["can0", "can0", "can1", "7"])
        ident = f"{fid:08X}" if rng.random() < 0.1 else f"{fid:03X}"
        if rng.random() < 0.01:
            ident = "20000080"  # a bus-error frame
        lines.append(f"({t:.6f}) {chan} {ident}#{data.hex().upper() if rng.random() < 0.5 else data.hex()}")
    return ("\n".join(lines) + ("\n" if rng.random() < 0.5 else "")).encode()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 400), chan=st.sampled_from([None, ("can0",), ("7", "can1")]))
def test_fuzzed_dbc_and_frames_bit_identical(seed, n, chan):
    rng = random.Random(seed)
    db = random_db(rng)
    raw = random_log(rng, db, n)
    smap = all_signals(db, chan, offset=rng.choice([0.0, -0.5]))
    (ref, rbad), (new, nbad) = both_ways(raw, db, smap)
    assert rbad == nbad
    assert_same(ref, new)


# -- fuzzed candump lines -----------------------------------------------------------------------
GOOD = ["(1700000000.000001) can0 123#DEADBEEF", "(1700000000.5) can1 7FF#", "(17.) vcan0 1FFFFFFF#0011",
        "(0) 3 001#01", "(1700000000.123456789012) can0 0B4#00"]
ODD_VALID = ["(1.0) can0 123#R", "(1.0) can0 123##100", "(1.0) can0 123#00 R", "(1.0)  can0 123#00",
             " (1.0) can0 123#00", "(1.0) can0 123#" + "00" * 12, "(١.0) can0 123#00"]
BAD = ["hello", "(1.0) can0 12G#00", "(1.0) can0 123#0", "(x) can0 123#00", "(1.0)can0 123#00",
       "(1.0) can0 123456789#00", "\u00e9t\u00e9", "(1.0) can0 123#00 X", "#", "(1.0) can0"]


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(lines=st.lists(st.one_of(st.sampled_from(GOOD), st.sampled_from(BAD), st.sampled_from(["", "   ", "\t"]),
                                st.sampled_from(ODD_VALID), st.text(max_size=30)), max_size=30),
       cr=st.booleans(), gz=st.booleans(), raw_bytes=st.binary(max_size=20))
def test_fuzzed_lines_same_frames_and_quarantine(lines, cr, gz, raw_bytes):
    db = load_dbc_text("BO_ 291 M: 4 X\n SG_ S : 0|16@1+ (0.1,0) [0|0] \"\" X\n")
    text = ("\r\n" if cr else "\n").join(lines).encode("utf-8", errors="surrogatepass") + raw_bytes
    if gz:
        text = gzip.compress(text)
    smap = all_signals(db)
    try:
        (ref, rbad), (new, nbad) = both_ways(text, db, smap)
    except Exception as e:  # both paths must then raise the same error
        with pytest.raises(type(e)):
            decode_frames(read_frames(io.BytesIO(text), ".log", []), db, smap)
        return
    assert rbad == nbad
    assert_same(ref, new)
    fa_ref = frames_from_messages(iter_frames(io.BytesIO(text), ".log", []))
    fa_new = read_frames(io.BytesIO(text), ".log", [])
    for k in ("t", "ids", "flags", "dlc"):
        assert np.array_equal(getattr(fa_ref, k), getattr(fa_new, k)), k
    assert [fa_ref.channels[c] for c in fa_ref.chan] == [fa_new.channels[c] for c in fa_new.chan]


def load_dbc_text(body: str):
    import cantools

    return cantools.database.load_string('VERSION ""\nBS_:\nBU_: X\n' + body, "dbc", strict=False)
