"""Append-only JSON-lines logs, flushed line by line, that survive a SIGKILL.

Every record is one line of JSON written with a single ``write`` and flushed at once, so a log cut by a crash
is intact up to its last complete line; :func:`read_jsonl` drops a torn last line and says so. NaN and
infinities become ``null`` (JSON has no NaN). No pickle anywhere.
"""
from __future__ import annotations

import json
import math
import os
import threading
from pathlib import Path


def _jsonable(v):
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if hasattr(v, "tolist") and not isinstance(v, (str, bytes)):  # numpy scalars and arrays
        return _jsonable(v.tolist())
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    return v


def dumps(record) -> str:
    return json.dumps(_jsonable(record), separators=(",", ":"), allow_nan=False)


class JsonLinesWriter:
    """Append records to a JSON-lines file. Thread-safe; each line flushed (and fsync'ed every
    ``fsync_every`` lines, and at close)."""

    def __init__(self, path, fsync_every: int = 50):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "a", encoding="utf-8")
        self._lock = threading.Lock()
        self._n = 0
        self._fsync_every = max(1, int(fsync_every))

    def write(self, record: dict) -> None:
        line = dumps(record) + "\n"
        with self._lock:
            if self._f.closed:
                raise ValueError(f"log {self.path} is closed")
            self._f.write(line)
            self._f.flush()
            self._n += 1
            if self._n % self._fsync_every == 0:
                os.fsync(self._f.fileno())

    def close(self) -> None:
        with self._lock:
            if not self._f.closed:
                self._f.flush()
                os.fsync(self._f.fileno())
                self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_jsonl(path, *, strict: bool = False) -> list[dict]:
    """Records of a JSON-lines file. A torn last line (a write cut by a crash) is dropped unless ``strict``;
    a bad line anywhere else raises ValueError naming the file and the line."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").split("\n")
    except OSError as exc:
        raise ValueError(f"{path}: cannot read log ({exc})") from exc
    out = []
    last = len(lines) - 1
    while last >= 0 and lines[last] == "":
        last -= 1
    for i, line in enumerate(lines[: last + 1]):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError as exc:
            if i == last and not strict:
                break  # torn final line
            raise ValueError(f"{path}:{i + 1}: not a JSON line ({exc})") from exc
    return out
