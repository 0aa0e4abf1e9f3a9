"""The loop: GPS and battery streams in, one JSON decision line per event out.

Recorded streams (regular files) are merged by their own timestamps and replayed as fast as
they can be read (``realtime=True`` waits for each timestamp). Live streams (stdin, a FIFO, a
serial port) are read by one thread each into a queue; when nothing arrives for a second the
clock still ticks, so a GPS that falls silent is answered ``stale_gps`` without waiting for
the next fix.

Output: a text stream (stdout) or a socket the car's controller listens on —
``unix:PATH`` or ``tcp:127.0.0.1:PORT`` (loopback only: the decision stream is not for the
network).
"""

from __future__ import annotations

import heapq
import ipaddress
import json
import queue
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

from pipeline.car.energy import Reading
from pipeline.car.runtime import CarRuntime
from pipeline.car.streams import Fix


class SinkError(Exception):
    """The output socket cannot be used."""


@dataclass
class LoopStats:
    """Counts of one run."""

    fixes: int = 0
    readings: int = 0
    decisions: int = 0
    ev: int = 0
    wall_s: float = 0.0


def open_sink(spec: str | None, stream=None) -> Callable[[str], None]:
    """A line writer for ``None``/``-`` (``stream``, default stdout), ``unix:PATH`` or ``tcp:HOST:PORT``.

    Raises
    ------
    SinkError
        An address that is not loopback, or a socket nobody listens on.
    """
    if spec in (None, "-"):
        out = stream or sys.stdout

        def write(line: str) -> None:
            out.write(line + "\n")
            out.flush()

        return write
    if spec.startswith("unix:"):
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        addr: object = spec[5:]
    elif spec.startswith("tcp:"):
        host, _, port = spec[4:].rpartition(":")
        try:
            ip = ipaddress.ip_address(host.strip("[]") if host != "localhost" else "127.0.0.1")
            port_n = int(port)
        except ValueError:
            raise SinkError(f"--out {spec}: expected tcp:127.0.0.1:PORT") from None
        if not ip.is_loopback:
            raise SinkError(f"--out {spec}: decisions go to this machine only (a loopback address)")
        sock = socket.socket(socket.AF_INET6 if ip.version == 6 else socket.AF_INET, socket.SOCK_STREAM)
        addr = (str(ip), port_n)
    else:
        raise SinkError(f"--out {spec}: expected -, unix:PATH or tcp:127.0.0.1:PORT")
    try:
        sock.connect(addr)
    except OSError as e:
        sock.close()
        raise SinkError(f"--out {spec}: cannot connect: {e.strerror or e}") from None

    def send(line: str) -> None:
        sock.sendall(line.encode() + b"\n")

    send.close = sock.close  # type: ignore[attr-defined]
    return send


def _events(fixes: Iterable[Fix], readings: Iterable[Reading] | None) -> Iterator[tuple[float, int, object]]:
    """Both recorded streams merged by time (a reading at the same time as a fix comes first)."""
    streams = [((f.t, 1, f) for f in fixes)]
    if readings is not None:
        streams.append(((r.t, 0, r) for r in readings))
    return heapq.merge(*streams, key=lambda e: (e[0], e[1]))


def _live_events(fixes: Iterable[Fix], readings: Iterable[Reading] | None, poll_s: float):
    """Arrival-order events from reader threads; ``None`` every ``poll_s`` of silence."""
    q: queue.Queue = queue.Queue(maxsize=10000)
    done = object()
    sources = [(fixes, 1)] + ([(readings, 0)] if readings is not None else [])

    def pump(src, kind):
        try:
            for item in src:
                q.put((item.t, kind, item))
        except Exception as e:  # a reader that breaks must not stop the loop: the clock goes on
            q.put((None, -1, e))
        finally:
            q.put(done)

    for src, kind in sources:
        threading.Thread(target=pump, args=(src, kind), daemon=True).start()
    open_n = len(sources)
    while open_n:
        try:
            ev = q.get(timeout=poll_s)
        except queue.Empty:
            yield None
            continue
        if ev is done:
            open_n -= 1
            continue
        yield ev


def run(rt: CarRuntime, fixes: Iterable[Fix], readings: Iterable[Reading] | None, write: Callable[[str], None],
        live: bool = False, realtime: bool = False, poll_s: float = 1.0,
        on_decision: Callable[[dict, Fix | None], None] | None = None) -> LoopStats:
    """Drive ``rt`` with the streams until they end; write each decision as a JSON line.

    Parameters
    ----------
    rt : CarRuntime
    fixes : iterable of Fix
    readings : iterable of Reading, optional
    write : callable
        Receives each JSON line (without the newline).
    live : bool
        Arrival order with a wall clock (stdin, FIFOs, serial ports); else merged by timestamps.
    realtime : bool
        With recorded streams, wait until each event's time comes (a replay at 1x).
    on_decision : callable, optional
        Also called with every decision and its fix (benchmarks).
    """
    st = LoopStats()
    w0 = time.perf_counter()
    last_t = None
    last_wall = time.monotonic()
    t_base = None

    def emit(d: dict, fix: Fix | None) -> None:
        st.decisions += 1
        st.ev += d["mode"] == "ev"
        write(json.dumps(d, separators=(",", ":")))
        if on_decision is not None:
            on_decision(d, fix)

    events = _live_events(fixes, readings, poll_s) if live else _events(fixes, readings)
    for ev in events:
        if ev is None:  # silence on a live stream: the clock still runs
            if last_t is not None:
                d = rt.tick(last_t + (time.monotonic() - last_wall))
                if d is not None:
                    emit(d, None)
            continue
        t, kind, item = ev
        if kind < 0:
            raise item
        if realtime and not live:
            if t_base is None:
                t_base = (t, time.monotonic())
            wait = (t - t_base[0]) - (time.monotonic() - t_base[1])
            if wait > 0:
                time.sleep(wait)
        d = rt.tick(t)
        if d is not None:
            emit(d, None)
        last_t, last_wall = t, time.monotonic()
        if kind == 0:
            st.readings += 1
            rt.on_energy(item.t, item.used_kwh, item.speed_ms)
        else:
            st.fixes += 1
            emit(rt.on_fix(item), item)
    st.wall_s = time.perf_counter() - w0
    return st
