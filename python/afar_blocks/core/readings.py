"""Sounder readings as CSV: one row per PN period, one column per ``meas`` key (t, power_db, quality_db,
snr_db, rss_dbfs, cfo_hz, delay_samples), in that order. NaN (pilot not detected) is written ``nan``.
Rows are flushed as they are written, so a run stopped by a signal leaves a complete file."""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from .messages import KEYS

COLUMNS = KEYS["meas"]


def _fmt(v) -> str:
    v = float(v)
    if math.isnan(v):
        return "nan"
    return repr(v)


class ReadingsCsvWriter:
    def __init__(self, path, flush_every: int = 1):
        self.path = Path(path)
        if self.path.parent and not self.path.parent.exists():
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "w", encoding="utf-8", newline="")
        self._f.write(",".join(COLUMNS) + "\n")
        self._f.flush()
        self.rows = 0
        self._flush_every = max(1, int(flush_every))

    def write(self, reading: dict) -> None:
        self._f.write(",".join(_fmt(reading[k]) for k in COLUMNS) + "\n")
        self.rows += 1
        if self.rows % self._flush_every == 0:
            self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_readings_csv(path) -> dict[str, np.ndarray]:
    """Columns of a readings CSV as float arrays; ValueError naming the file if it is not one."""
    path = Path(path)
    try:
        with open(path, encoding="utf-8", newline="") as f:
            rows = list(csv.reader(f))
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc})") from exc
    if not rows or [c.strip() for c in rows[0]] != list(COLUMNS):
        raise ValueError(f"{path}: not a readings CSV (header must be {','.join(COLUMNS)})")
    body = [r for r in rows[1:] if r]
    try:
        a = np.array([[float(v) for v in r] for r in body], dtype=np.float64).reshape(-1, len(COLUMNS))
    except ValueError as exc:
        raise ValueError(f"{path}: bad value ({exc})") from exc
    return {k: a[:, i] for i, k in enumerate(COLUMNS)}
