"""A campaign's output folder: one campaign at a time, and no torn line left behind.

``acquire(folder)`` takes an exclusive lock (``flock`` on ``folder/.campaign.lock``,
released when the campaign ends or its process dies); a second campaign on the same
folder is refused with one line naming the holder. ``repair(results)`` removes what a
killed campaign may leave in its ``results.jsonl``: an unterminated last line, or any
line that is not a JSON object, so a resumed campaign's file is the one an
uninterrupted run would have written.
"""
from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path

LOCK_NAME = ".campaign.lock"


class FolderLock:
    def __init__(self, fd: int, path: Path):
        self._fd: int | None = fd
        self.path = path

    def release(self) -> None:
        if self._fd is not None:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = None

    def __enter__(self) -> "FolderLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self) -> None:
        self.release()


def acquire(folder: Path, error: type[Exception]) -> FolderLock:
    """The folder's exclusive lock, or ``error`` if another campaign holds it."""
    path = Path(folder) / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = os.read(fd, 64).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise error(f"{folder}: another campaign (pid {holder}) is writing to this folder; "
                    f"wait for it to end or give another --out") from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    return FolderLock(fd, path)


def repair(results: Path) -> int:
    """Remove torn or malformed lines from ``results`` (a JSON-lines file); returns how many."""
    results = Path(results)
    if not results.exists():
        return 0
    raw = results.read_bytes()
    lines = raw.split(b"\n")
    tail = lines.pop()  # after the last newline: b"" when the file ends cleanly
    keep, removed = [], 1 if tail.strip() else 0
    for line in lines:
        if not line.strip():
            continue
        try:
            ok = isinstance(json.loads(line), dict)
        except ValueError:
            ok = False
        if ok:
            keep.append(line)
        else:
            removed += 1
    if removed:
        tmp = results.with_name(results.name + ".repair")
        with open(tmp, "wb") as f:
            f.write(b"".join(line + b"\n" for line in keep))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, results)
    return removed
