"""The reference CAN decode: python-can's frames decoded one by one with cantools.

This is how session 1 decoded (the behaviour kerb's numpy parser and vectorised decoder must keep,
bit for bit): ``tests/test_ingest_can_vector.py`` compares the two, and ``python -m bench ingest``
times them against each other. A plain module both import, so neither imports the other.
"""

from __future__ import annotations

import numpy as np

from pipeline.ingest.can.read import Decoded


def reference_decode(frames, db, smap) -> Decoded:
    """Frame by frame with cantools, as session 1 decoded (the behaviour to keep)."""
    out = Decoded()
    by_id = {m.frame_id: m for m in db.messages}
    wanted = smap.by_message()
    wanted_id = {m.frame_id: wanted[m.name] for m in db.messages if m.name in wanted}
    samples = {q: ([], []) for q in smap.signals}
    channels = set(smap.channels) if smap.channels else None
    for msg in frames:
        out.frames_read += 1
        if channels is not None and str(msg.channel) not in channels:
            out.frames_other_channel += 1
            continue
        if msg.is_error_frame or msg.is_remote_frame:
            out.frames_unknown += 1
            continue
        m = by_id.get(msg.arbitration_id)
        if m is None:
            out.frames_unknown += 1
            continue
        try:
            values = m.decode(bytes(msg.data), decode_choices=False, scaling=True)
        except Exception as e:
            out.frames_failed += 1
            key = (msg.arbitration_id, f"{type(e).__name__}: {str(e)[:160]}")
            if key not in out.failures:
                out.failures[key] = [1, out.frames_read, f"({msg.timestamp:.6f}) {msg.channel} "
                                     f"{msg.arbitration_id:03X}#{bytes(msg.data).hex().upper()}"]
            else:
                out.failures[key][0] += 1
            continue
        out.frames_decoded += 1
        for sig, q in wanted_id.get(msg.arbitration_id, ()):
            v = values.get(sig)
            if v is not None:
                samples[q][0].append(msg.timestamp + smap.time_offset_s)
                samples[q][1].append(float(v))
    out.samples = {q: (np.asarray(t, dtype=float), np.asarray(v, dtype=float)) for q, (t, v) in samples.items()}
    return out
