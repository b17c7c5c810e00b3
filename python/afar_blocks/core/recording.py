"""IQ recordings: SigMF (``.sigmf-meta`` + ``.sigmf-data``, cf32_le or ci16_le) and raw ``.cfile`` (complex64).

Pure numpy and JSON (no GNU Radio, no third-party SigMF library needed; the files are real SigMF 1.x and the
tests check them with the ``sigmf`` package's own validator). Everything that can be wrong with a file is
checked when it is opened, and reported as a :class:`RecordingError` that names the file and the problem:
missing, truncated, wrong datatype, inconsistent metadata.

Times: a capture segment's ``core:datetime`` (ISO 8601, UTC, any number of fraction digits) is the time of its
first sample; :meth:`Recording.rx_times` gives them as UHD-style ``(offset, whole seconds, fraction)`` so that a
replayed recording carries its own times (the SigMF source turns them into ``rx_time`` tags).
"""
from __future__ import annotations

import calendar
import dataclasses
import hashlib
import json
import math
import os
import re
import time
from pathlib import Path

import numpy as np

SIGMF_VERSION = "1.2.0"
DATATYPES = {"cf32_le": 8, "ci16_le": 4}  # bytes per complex sample
CI16_SCALE = 32768.0  # as the sigmf package and UHD read it: 32768 <-> 1.0 (writes saturate at 32767)


class RecordingError(ValueError):
    """A recording that cannot be read as it claims to be; the message names the file and the problem."""


# ---------------------------------------------------------------------------------------------- time stamps
_ISO = re.compile(r"^(\d{4})-(\d\d)-(\d\d)T(\d\d):(\d\d):(\d\d)(\.\d+)?(Z|[+-]\d\d:?\d\d)?$")


def parse_datetime(s: str) -> tuple[int, float]:
    """ISO 8601 UTC time (``2023-11-09T15:04:05.123456789Z``) as (whole UNIX seconds, fraction), keeping every
    digit of the fraction. ValueError if it is not one."""
    m = _ISO.match(s.strip()) if isinstance(s, str) else None
    if not m:
        raise ValueError(f"not an ISO 8601 date-time: {s!r}")
    y, mo, d, hh, mm, ss = (int(m.group(i)) for i in range(1, 7))
    secs = calendar.timegm((y, mo, d, hh, mm, ss, 0, 0, 0))
    frac = float("0" + m.group(7)) if m.group(7) else 0.0
    tz = m.group(8)
    if tz and tz != "Z":
        sign = 1 if tz[0] == "+" else -1
        tzd = tz[1:].replace(":", "")
        secs -= sign * (int(tzd[:2]) * 3600 + int(tzd[2:]) * 60)
    return secs, frac


def format_datetime(secs: int, frac: float = 0.0) -> str:
    """(whole UNIX seconds, fraction) as ISO 8601 UTC with nanoseconds (``...T15:04:05.123456789Z``)."""
    secs, frac = int(secs), float(frac)
    carry = math.floor(frac)
    secs, frac = secs + carry, frac - carry
    ns = int(round(frac * 1e9))
    if ns >= 1_000_000_000:
        secs, ns = secs + 1, ns - 1_000_000_000
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(secs)) + f".{ns:09d}Z"


def split_time(t: float) -> tuple[int, float]:
    """Float seconds as (whole seconds, fraction in [0, 1))."""
    s = math.floor(t)
    return int(s), float(t - s)


# ---------------------------------------------------------------------------------------------- recordings
@dataclasses.dataclass
class Capture:
    sample_start: int
    frequency: float | None = None
    datetime: str | None = None

    @property
    def rx_time(self) -> tuple[int, float] | None:
        return parse_datetime(self.datetime) if self.datetime else None


@dataclasses.dataclass
class Recording:
    """An opened, validated recording. ``num_samples`` complex samples at ``samp_rate``; ``read`` returns them
    as complex64 (ci16 scaled so that 32767 is 1.0)."""

    data_path: Path
    datatype: str
    samp_rate: float
    num_samples: int
    meta_path: Path | None = None
    frequency: float | None = None
    captures: list = dataclasses.field(default_factory=list)
    meta: dict | None = None

    @property
    def duration_s(self) -> float:
        return self.num_samples / self.samp_rate

    def memmap(self) -> np.ndarray:
        """The raw samples, memory-mapped: complex64 for cf32_le, int16 pairs (n, 2) for ci16_le."""
        if self.num_samples == 0:
            return np.zeros((0,) if self.datatype == "cf32_le" else (0, 2),
                            np.complex64 if self.datatype == "cf32_le" else np.int16)
        if self.datatype == "cf32_le":
            return np.memmap(self.data_path, dtype="<c8", mode="r", shape=(self.num_samples,))
        return np.memmap(self.data_path, dtype="<i2", mode="r", shape=(self.num_samples, 2))

    def read(self, start: int = 0, count: int | None = None) -> np.ndarray:
        """Samples start..start+count (clipped to the recording) as complex64."""
        start = max(0, int(start))
        end = self.num_samples if count is None else min(self.num_samples, start + int(count))
        if end <= start:
            return np.zeros(0, np.complex64)
        return to_complex64(self.memmap()[start:end], self.datatype)

    def rx_times(self) -> list[tuple[int, int, float]]:
        """(sample offset, whole seconds, fraction) of every capture that has a time stamp."""
        out = []
        for c in self.captures:
            rt = c.rx_time
            if rt is not None:
                out.append((c.sample_start, rt[0], rt[1]))
        return out

    def time_of(self, sample: int) -> float | None:
        """Time stamp of a sample (float seconds) from the capture it lies in, or None without times."""
        best = None
        for off, s, f in self.rx_times():
            if off <= sample:
                best = (off, s, f)
        if best is None:
            return None
        off, s, f = best
        return s + f + (sample - off) / self.samp_rate


def to_complex64(raw: np.ndarray, datatype: str) -> np.ndarray:
    if datatype == "cf32_le":
        return np.asarray(raw, dtype=np.complex64)
    a = np.asarray(raw, dtype=np.float32).reshape(-1, 2) * np.float32(1.0 / CI16_SCALE)
    return a.view(np.complex64).ravel()


def sigmf_paths(path) -> tuple[Path, Path]:
    """(meta, data) paths of a SigMF recording given either file or the base name."""
    p = Path(path)
    name = p.name
    for ext in (".sigmf-meta", ".sigmf-data", ".sigmf"):
        if name.endswith(ext):
            base = p.with_name(name[: -len(ext)])
            break
    else:
        base = p
    return base.with_name(base.name + ".sigmf-meta"), base.with_name(base.name + ".sigmf-data")


def is_sigmf(path) -> bool:
    n = str(path)
    return n.endswith((".sigmf-meta", ".sigmf-data", ".sigmf")) or sigmf_paths(path)[0].is_file()


def open_recording(path, samp_rate: float | None = None, *, verify_checksum: bool = False) -> Recording:
    """A SigMF recording (meta or data file or base name) or a raw complex64 file (``samp_rate`` needed)."""
    if is_sigmf(path):
        return open_sigmf(path, verify_checksum=verify_checksum)
    if samp_rate is None:
        raise RecordingError(f"{path}: a raw complex64 file carries no sample rate: give it (--samp-rate)")
    return open_cfile(path, samp_rate)


def open_cfile(path, samp_rate: float) -> Recording:
    """A raw complex64 (interleaved little-endian float32 I/Q) file, as GNU Radio's file sink writes it."""
    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"{p}: no such file")
    try:
        samp_rate = float(samp_rate)
    except (TypeError, ValueError):
        raise RecordingError(f"{p}: sample rate {samp_rate!r} is not a number") from None
    if not (math.isfinite(samp_rate) and samp_rate > 0):
        raise RecordingError(f"{p}: sample rate must be positive, got {samp_rate}")
    size = p.stat().st_size
    if size % 8:
        raise RecordingError(f"{p}: truncated: {size} bytes is not a whole number of complex64 samples "
                             f"(8 bytes each; {size % 8} bytes left over)")
    if size == 0:
        raise RecordingError(f"{p}: empty file (no samples)")
    return Recording(data_path=p, datatype="cf32_le", samp_rate=samp_rate, num_samples=size // 8)


def _num(meta_path, where, key, v, *, positive=False, integer=False):
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    if ok and integer:
        ok = float(v).is_integer() and v >= 0
    if ok and positive:
        ok = v > 0
    if not ok:
        need = "a non-negative integer" if integer else "a positive number" if positive else "a number"
        raise RecordingError(f"{meta_path}: inconsistent metadata: {where} {key} must be {need}, got {v!r}")
    return int(v) if integer else float(v)


def open_sigmf(path, *, verify_checksum: bool = False) -> Recording:
    """Open and validate a SigMF recording (single channel, cf32_le or ci16_le)."""
    meta_path, data_path = sigmf_paths(path)
    if not meta_path.is_file():
        raise RecordingError(f"{meta_path}: no such file (the SigMF metadata of {data_path.name})")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise RecordingError(f"{meta_path}: not a text file ({exc})") from None
    except json.JSONDecodeError as exc:
        raise RecordingError(f"{meta_path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("global"), dict):
        raise RecordingError(f"{meta_path}: inconsistent metadata: no 'global' object")
    g = meta["global"]
    if g.get("core:metadata_only"):
        raise RecordingError(f"{meta_path}: metadata only (core:metadata_only): the recording holds no samples")
    if "core:dataset" in g:  # a non-conforming dataset named in the metadata
        ds = g["core:dataset"]
        if not isinstance(ds, str) or "/" in ds or "\\" in ds:
            raise RecordingError(f"{meta_path}: inconsistent metadata: core:dataset must be a file name, got {ds!r}")
        data_path = meta_path.with_name(ds)
    dt = g.get("core:datatype")
    if dt is None:
        raise RecordingError(f"{meta_path}: inconsistent metadata: global core:datatype is missing")
    if dt not in DATATYPES:
        raise RecordingError(f"{meta_path}: datatype {dt!r} is not supported (only {', '.join(DATATYPES)}: "
                             "complex float32 or int16, little-endian)")
    if "core:sample_rate" not in g:
        raise RecordingError(f"{meta_path}: inconsistent metadata: global core:sample_rate is missing")
    fs = _num(meta_path, "global", "core:sample_rate", g["core:sample_rate"], positive=True)
    nch = g.get("core:num_channels", 1)
    if nch != 1:
        raise RecordingError(f"{meta_path}: {nch!r} channels: only single-channel recordings are supported")
    if not data_path.is_file():
        raise RecordingError(f"{data_path}: no such file (the SigMF data of {meta_path.name})")
    size = data_path.stat().st_size
    offset_bytes = 0
    trailing = g.get("core:trailing_bytes", 0)
    trailing = _num(meta_path, "global", "core:trailing_bytes", trailing, integer=True)
    payload = size - trailing
    bps = DATATYPES[dt]
    if payload < 0:
        raise RecordingError(f"{data_path}: truncated: {size} bytes, shorter than its {trailing} trailing bytes")
    if payload % bps:
        raise RecordingError(f"{data_path}: truncated: {payload} bytes is not a whole number of {dt} samples "
                             f"({bps} bytes each; {payload % bps} bytes left over)")
    n = (payload - offset_bytes) // bps

    caps_raw = meta.get("captures", [])
    if not isinstance(caps_raw, list):
        raise RecordingError(f"{meta_path}: inconsistent metadata: 'captures' must be a list")
    captures = []
    prev = -1
    for i, c in enumerate(caps_raw):
        if not isinstance(c, dict) or "core:sample_start" not in c:
            raise RecordingError(f"{meta_path}: inconsistent metadata: capture {i} has no core:sample_start")
        start = _num(meta_path, f"capture {i}", "core:sample_start", c["core:sample_start"], integer=True)
        if start <= prev:
            raise RecordingError(f"{meta_path}: inconsistent metadata: captures out of order (capture {i} starts "
                                 f"at sample {start}, after {prev})")
        if start >= max(n, 1):
            raise RecordingError(f"{meta_path}: inconsistent metadata: capture {i} starts at sample {start} but "
                                 f"{data_path.name} holds {n} samples (truncated data?)")
        prev = start
        freq = c.get("core:frequency")
        if freq is not None:
            freq = _num(meta_path, f"capture {i}", "core:frequency", freq)
        dtm = c.get("core:datetime")
        if dtm is not None:
            try:
                parse_datetime(dtm)
            except ValueError:
                raise RecordingError(f"{meta_path}: inconsistent metadata: capture {i} core:datetime {dtm!r} is "
                                     "not ISO 8601 (e.g. 2023-11-09T15:04:05.123Z)") from None
        captures.append(Capture(start, freq, dtm))
    if not captures:
        captures = [Capture(0)]
    if captures[0].sample_start != 0:
        raise RecordingError(f"{meta_path}: inconsistent metadata: the first capture starts at sample "
                             f"{captures[0].sample_start}, not 0")
    anns = meta.get("annotations", [])
    if not isinstance(anns, list):
        raise RecordingError(f"{meta_path}: inconsistent metadata: 'annotations' must be a list")
    for i, a in enumerate(anns):
        if not isinstance(a, dict) or "core:sample_start" not in a:
            raise RecordingError(f"{meta_path}: inconsistent metadata: annotation {i} has no core:sample_start")
        s0 = _num(meta_path, f"annotation {i}", "core:sample_start", a["core:sample_start"], integer=True)
        cnt = _num(meta_path, f"annotation {i}", "core:sample_count", a.get("core:sample_count", 0), integer=True)
        if s0 + cnt > n:
            raise RecordingError(f"{meta_path}: inconsistent metadata: annotation {i} covers samples {s0}.."
                                 f"{s0 + cnt} but {data_path.name} holds {n} (truncated data?)")
    if n == 0:
        raise RecordingError(f"{data_path}: empty (no samples)")
    want = g.get("core:sha512")
    if verify_checksum and want:
        h = hashlib.sha512()
        with open(data_path, "rb") as f:
            for blk in iter(lambda: f.read(1 << 22), b""):
                h.update(blk)
        if h.hexdigest() != want:
            raise RecordingError(f"{data_path}: the data does not match its core:sha512 (corrupt or truncated)")
    freq0 = next((c.frequency for c in captures if c.frequency is not None), None)
    return Recording(data_path=data_path, datatype=dt, samp_rate=fs, num_samples=n, meta_path=meta_path,
                     frequency=freq0, captures=captures, meta=meta)


# ---------------------------------------------------------------------------------------------- writing
class SigmfWriter:
    """Write a SigMF recording as it goes: samples appended to ``<base>.sigmf-data``, the metadata written at
    :meth:`close` (and by :meth:`flush_meta`), with one capture per time stamp (``add_capture``: the first
    sample, and every discontinuity such as a receiver overflow)."""

    def __init__(self, path, samp_rate: float, *, datatype: str = "cf32_le", frequency: float | None = None,
                 description: str = "", hw: str = "", author: str = "", recorder: str = "gr-afar",
                 extra_global: dict | None = None):
        if datatype not in DATATYPES:
            raise ValueError(f"datatype must be one of {', '.join(DATATYPES)}, got {datatype!r}")
        if not (samp_rate > 0):
            raise ValueError(f"sample rate must be positive, got {samp_rate}")
        self.meta_path, self.data_path = sigmf_paths(path)
        self.meta_path.parent.mkdir(parents=True, exist_ok=True)
        self.datatype = datatype
        self.samp_rate = float(samp_rate)
        self.frequency = frequency
        self.num_samples = 0
        self._captures: list[dict] = []
        self._annotations: list[dict] = []
        self._global = {"core:datatype": datatype, "core:sample_rate": self.samp_rate, "core:version": SIGMF_VERSION,
                        "core:num_channels": 1, "core:recorder": recorder}
        for k, v in (("core:description", description), ("core:hw", hw), ("core:author", author)):
            if v:
                self._global[k] = v
        self._global.update(extra_global or {})
        self._f = open(self.data_path, "wb")
        self._hash = hashlib.sha512()

    def add_capture(self, sample_start: int | None = None, *, rx_time: tuple[int, float] | None = None,
                    frequency: float | None = None, **extra) -> None:
        s = self.num_samples if sample_start is None else int(sample_start)
        if self._captures and s <= self._captures[-1]["core:sample_start"]:
            if s == self._captures[-1]["core:sample_start"]:
                self._captures.pop()
            else:
                raise ValueError("captures must be added in sample order")
        c = {"core:sample_start": s}
        f = self.frequency if frequency is None else frequency
        if f is not None:
            c["core:frequency"] = float(f)
        if rx_time is not None:
            c["core:datetime"] = format_datetime(*rx_time)
        c.update(extra)
        self._captures.append(c)

    def annotate(self, sample_start: int, sample_count: int, comment: str, **extra) -> None:
        a = {"core:sample_start": int(sample_start), "core:sample_count": int(sample_count), "core:comment": comment}
        a.update(extra)
        self._annotations.append(a)

    def annotate_gap(self, sample_start: int, lost_samples: int, t: float | None = None) -> None:
        """A receiver overflow: ``lost_samples`` samples are missing just before sample ``sample_start`` (whose
        capture has the time after the gap). An annotation of no samples at that point (label "overflow"), and
        the totals in the global fields ``afar:overflows`` and ``afar:lost_samples``."""
        extra = {"core:label": "overflow", "afar:lost_samples": int(lost_samples),
                 "afar:gap_s": int(lost_samples) / self.samp_rate}
        if t is not None:
            extra["afar:resume_time"] = float(t)
        self.annotate(sample_start, 0, f"receiver overflow: {int(lost_samples)} samples "
                      f"({int(lost_samples) / self.samp_rate * 1e3:.3f} ms) lost before this sample", **extra)
        self._global["afar:overflows"] = self._global.get("afar:overflows", 0) + 1
        if lost_samples > 0:
            self._global["afar:lost_samples"] = self._global.get("afar:lost_samples", 0) + int(lost_samples)

    def write(self, samples) -> None:
        """Append complex samples (complex64/128 array; or int16 pairs for ci16_le, written as they are)."""
        a = np.asarray(samples)
        if self.datatype == "cf32_le":
            b = np.ascontiguousarray(a, dtype="<c8")
        elif a.dtype == np.int16:
            b = np.ascontiguousarray(a.reshape(-1, 2), dtype="<i2")
        else:
            v = np.asarray(a, np.complex64).view(np.float32) * CI16_SCALE
            b = np.clip(np.round(v), -32768, 32767).astype("<i2")
        raw = b.tobytes()
        self._f.write(raw)
        self._hash.update(raw)
        self.num_samples += len(raw) // DATATYPES[self.datatype]

    def metadata(self) -> dict:
        caps = self._captures or [{"core:sample_start": 0}]
        g = dict(self._global)
        g["core:sha512"] = self._hash.hexdigest()
        return {"global": g, "captures": caps, "annotations": self._annotations}

    def flush_meta(self) -> None:
        if not self._f.closed:
            self._f.flush()
        tmp = self.meta_path.with_name(self.meta_path.name + ".tmp")
        tmp.write_text(json.dumps(self.metadata(), indent=2) + "\n", encoding="utf-8")
        os.replace(tmp, self.meta_path)

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()
            self.flush_meta()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def write_sigmf(path, samples, samp_rate: float, *, datatype: str = "cf32_le", frequency: float | None = None,
                rx_time: tuple[int, float] | None = None, description: str = "") -> Recording:
    """A whole SigMF recording in one call (for tests and tools); returns it opened."""
    with SigmfWriter(path, samp_rate, datatype=datatype, frequency=frequency, description=description) as w:
        w.add_capture(0, rx_time=rx_time)
        w.write(samples)
    return open_sigmf(path)
