"""What is new in the inbox: files whose content (sha256) is not ingested yet.

A file is new by content, not by name: the same bytes delivered again, under its old name or
another, are skipped, and so is a second copy inside one delivery. Hashes are cached by size
and modification time (:class:`pipeline.nightly.state.FileHashes`), so an unchanged inbox costs
a ``stat`` per file.
"""

from __future__ import annotations

from collections.abc import Callable

from pipeline.nightly.config import KINDS


def new_inbox_files(cfg, hashes, already: set, workers: int, start_cluster: Callable[[], None]) -> list[tuple]:
    """``(vehicle, kind, [(path, sha256), ...])`` per vehicle and source kind with new content.

    Parameters
    ----------
    cfg : NightlyConfig
        The vehicles and their inbox globs.
    hashes : FileHashes
        The hash cache (flushed before returning).
    already : set
        ``(sha256, kind)`` of what is ingested.
    workers : int
        Threads hashing files not hashed before.
    start_cluster : callable
        Starts the local cluster (idempotent): called before the first new file is hashed, so
        the workers start while the rest is checked.
    """
    todo = []
    inbox = {(v.vehicle_id, kind): v.files(kind) for v in cfg.vehicles for kind in KINDS}
    # Files not hashed before are new content (most likely): a local cluster's workers
    # start while they are hashed, one thread per worker process (hashlib frees the GIL).
    hashes.prefetch([f for files in inbox.values() for f in files], workers, before=start_cluster)
    for v in cfg.vehicles:
        for kind in KINDS:
            new, seen = [], set()
            for f in inbox[(v.vehicle_id, kind)]:
                sha = hashes.sha256(f)
                if sha in seen or (sha, kind) in already:
                    continue  # the same content delivered again (maybe under another name)
                seen.add(sha)
                new.append((f, sha))
            if new:
                todo.append((v, kind, new))
                start_cluster()  # (if not yet) the workers start while the rest is checked
    hashes.flush()
    return todo


def new_density_files(cfg, hashes, already: set, warnings: list) -> list[tuple]:
    """``(path, source)`` of density files not ingested yet; a glob matching nothing is a warning."""
    new = []
    for i, src in enumerate(cfg.density):
        if not src.files():  # a glob that matches nothing is said, not silently skipped
            warnings.append(f"density[{i}]: no file matches {src.pattern}")
        for f in src.files():
            if (hashes.sha256(f), "density") not in already:
                new.append((f, src))
    return new
