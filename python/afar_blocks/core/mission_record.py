"""What a mission leaves behind (no GNU Radio): its log, its readings and samples, its estimates, maps and path.

:class:`MissionRecorder` owns an output folder for one mission (simulated or real) and writes, as the mission
goes:

- ``mission.jsonl``: the mission log, append-only JSON lines flushed per line (:class:`~.jsonlog.JsonLinesWriter`):
  the :class:`~.mission.Mission`'s own records (takeoff, sample, estimate, target, command, control, phase,
  error, resumed, ...) plus ``run`` (how the mission was started), ``position`` (the drone's telemetry at
  1 Hz: the path, and where a resumed mission puts the vehicle back), ``fault`` (a fault injected), ``end``;
- ``readings.csv`` (one row per PN period, :data:`~.readings.COLUMNS`) and ``samples.csv``
  (:data:`SAMPLE_COLUMNS`), flushed per row;

and at the end ``estimates.json`` (the marks with their errors against the truth, when it is known),
``path.geojson`` / ``path.kml`` (:mod:`.geoexport`) and ``summary.json``. The radio map is captured at each mark
in the mission's own thread (:meth:`MissionRecorder.capture_mark`, through :class:`MissionLog`), and drawn later
by whoever calls :meth:`MissionRecorder.draw_pending` (``map_3min.png``, ``map_10min.png``).

Resuming: :func:`resume_point` reads what a log says about where the mission stood; the files are then
appended to (:func:`repair_tail` first cuts a line torn by a crash, the only bytes ever removed).

Faults for the simulated missions: :func:`parse_fault` (``KIND:T[:DURATION[:INR_DB]]``, T in seconds of mission
time after takeoff).
"""
from __future__ import annotations

import json
import math
import os
import queue
import threading
import time
from pathlib import Path

from .field import AFAR_FIELD, Field
from .geodesy import distance_m
from .jsonlog import JsonLinesWriter, dumps, read_jsonl
from .messages import KEYS
from .readings import COLUMNS as READING_COLUMNS

SAMPLE_COLUMNS = ("t_mission",) + KEYS["sample"] + ("kind", "bound_db", "floor_db")
LOG_NAME = "mission.jsonl"

# --- faults -------------------------------------------------------------------------------------------------
FAULT_KINDS = ("gps_dropout", "link_down", "interference", "gap")
FAULT_DEFAULTS = {"gps_dropout": {"duration_s": 10.0}, "link_down": {"duration_s": 5.0},
                  "interference": {"duration_s": 8.0, "inr_db": 30.0}, "gap": {"duration_s": 0.1}}


def parse_fault(text: str) -> dict:
    """``KIND:T[:DURATION[:INR_DB]]`` -> {"kind", "t", "duration_s"[, "inr_db"]}: T in seconds of mission time
    (after takeoff); DURATION in seconds (a gap drops that much of the sample stream); INR_DB for interference
    (dB above the thermal noise). Defaults: gps_dropout 10 s, link_down 5 s, interference 8 s at 30 dB, gap
    0.1 s."""
    parts = [p.strip() for p in str(text).split(":")]
    kind = parts[0]
    if kind not in FAULT_KINDS:
        raise ValueError(f"fault {text!r}: kind must be one of {', '.join(FAULT_KINDS)} (KIND:T[:DURATION[:INR_DB]])")
    if len(parts) < 2 or len(parts) > (4 if kind == "interference" else 3):
        raise ValueError(f"fault {text!r}: expected {kind}:T[:DURATION{':INR_DB' if kind == 'interference' else ''}]")
    try:
        nums = [float(p) for p in parts[1:]]
    except ValueError:
        raise ValueError(f"fault {text!r}: T, DURATION and INR_DB must be numbers") from None
    if not all(math.isfinite(v) for v in nums) or nums[0] < 0:
        raise ValueError(f"fault {text!r}: T must be a finite time >= 0 s after takeoff")
    f = {"kind": kind, "t": nums[0], **FAULT_DEFAULTS[kind]}
    if len(nums) > 1:
        if not nums[1] > 0:
            raise ValueError(f"fault {text!r}: DURATION must be > 0 s")
        f["duration_s"] = nums[1]
    if len(nums) > 2:
        f["inr_db"] = nums[2]
    return f


# --- files ----------------------------------------------------------------------------------------------------
def repair_tail(path) -> int:
    """Make a file end with a complete line before appending to it: a last line without its newline is cut off
    (a crash tore it), unless it is a complete JSON record (then the newline is added). Returns the bytes
    removed."""
    p = Path(path)
    if not p.exists() or p.stat().st_size == 0:
        return 0
    with open(p, "rb+") as f:
        f.seek(0, os.SEEK_END)
        size = f.tell()
        f.seek(max(0, size - 1))
        if f.read(1) == b"\n":
            return 0
        # find the start of the last line
        pos, chunk = size, 4096
        start = 0
        while pos > 0:
            lo = max(0, pos - chunk)
            f.seek(lo)
            buf = f.read(pos - lo)
            i = buf.rfind(b"\n")
            if i >= 0:
                start = lo + i + 1
                break
            pos = lo
        f.seek(start)
        tail = f.read()
        if p.suffix == ".jsonl":
            try:
                json.loads(tail.decode("utf-8"))
                f.seek(0, os.SEEK_END)
                f.write(b"\n")
                return 0
            except (UnicodeDecodeError, json.JSONDecodeError):
                pass
        f.truncate(start)
        return size - start


def _fmt(v) -> str:
    if v is None:
        return "nan"
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, (int, float)):
        v = float(v)
        return "nan" if math.isnan(v) else repr(v)
    s = str(v)
    return '"' + s.replace('"', '""') + '"' if any(c in s for c in ',"\n') else s


class CsvLog:
    """A CSV file with fixed columns, one row per record, flushed per row; opened to append (the header is
    checked, a row torn by a crash cut off) or created with its header."""

    def __init__(self, path, columns, append: bool = False):
        self.path = Path(path)
        self.columns = tuple(columns)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        header = ",".join(self.columns)
        exists = self.path.exists() and self.path.stat().st_size > 0
        if append and exists:
            repair_tail(self.path)
            with open(self.path, encoding="utf-8") as f:
                first = f.readline().rstrip("\n")
            if first != header:
                raise ValueError(f"{self.path}: cannot append, its header is not {header}")
            self._f = open(self.path, "a", encoding="utf-8", newline="")
        else:
            self._f = open(self.path, "w", encoding="utf-8", newline="")
            self._f.write(header + "\n")
            self._f.flush()
        self._lock = threading.Lock()
        self.rows = 0

    def write(self, rec: dict) -> None:
        line = ",".join(_fmt(rec.get(k)) for k in self.columns) + "\n"
        with self._lock:
            if self._f.closed:
                return
            self._f.write(line)
            self._f.flush()
            self.rows += 1

    def close(self) -> None:
        with self._lock:
            if not self._f.closed:
                self._f.close()


SAMPLE_TEXT = ("reason", "kind")


def read_samples_csv(path) -> list[dict]:
    """The samples of a ``samples.csv`` (what :class:`CsvLog` writes with :data:`SAMPLE_COLUMNS`: afar_sim's,
    afar_rx_usrp's): dicts with floats, ``accepted`` a bool, ``reason`` and ``kind`` text. A row torn by a crash
    (the last, with too few fields) is dropped; any other malformed row is an error naming its line."""
    import csv
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such samples file")
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise ValueError(f"{path}: empty file")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in ("t_end", "lat", "lon", "alt_m", "power_db", "accepted", "kind") if c not in header]
    if missing:
        raise ValueError(f"{path}: not a samples file: lacks column(s) {', '.join(missing)}")
    body = rows[1:]
    if body and len(body[-1]) < len(header):
        body = body[:-1]                        # torn by a crash mid-row
    out = []
    for i, r in enumerate(body):
        if not r:
            continue
        if len(r) != len(header):
            raise ValueError(f"{path}: line {i + 2} has {len(r)} fields, the header has {len(header)}")
        rec = {}
        for k, v in zip(header, r):
            if k in SAMPLE_TEXT:
                rec[k] = v
            elif k == "accepted":
                rec[k] = v.strip() in ("1", "True", "true")
            else:
                try:
                    rec[k] = float(v)
                except ValueError:
                    raise ValueError(f"{path}: line {i + 2}: {k} is not a number: {v!r}") from None
        out.append(rec)
    return out


class MissionLog:
    """The mission's JSON-lines log (what :class:`~.mission.Mission` takes as ``log``), which also tells
    observers about each record it writes (``observers``: callables (record) -> None, called in the writer's
    thread; they must be quick and must not raise)."""

    def __init__(self, path):
        self.writer = JsonLinesWriter(path)
        self.path = self.writer.path
        self.observers = []
        self.records = 0

    def write(self, rec: dict) -> None:
        self.writer.write(rec)
        self.records += 1
        for fn in self.observers:
            try:
                fn(rec)
            except Exception:  # noqa: BLE001 - a display or capture problem must not stop the mission
                pass

    def close(self) -> None:
        self.writer.close()


# --- resuming -------------------------------------------------------------------------------------------------
def resume_point(records: list[dict]) -> dict:
    """Where a mission log leaves the mission: ``run`` (the first run record, or None), ``t`` (the latest
    mission-clock time in it), ``position`` (the last position record, or None), ``t0`` (takeoff time or None),
    ``t_mission`` (mission time at ``t``), ``marks`` (names of the marks given), ``done`` (the mission reached
    its end), ``records``."""
    run = next((r for r in records if r.get("kind") == "run"), None)
    t_last = -math.inf
    pos = None
    t0 = None
    marks = []
    done = False
    for r in records:
        k = r.get("kind")
        for key in ("t", "t_end"):
            v = r.get(key)
            if isinstance(v, (int, float)) and math.isfinite(v):
                t_last = max(t_last, float(v))
        if k == "position":
            pos = r
        elif k == "takeoff":
            t0 = float(r["t0"])
        elif k == "estimate" and r.get("mark") not in (None, "live"):
            marks.append(r["mark"])
        elif k == "phase" and r.get("to") == "done":
            done = True
        elif k == "end" and r.get("done"):
            done = True
        elif k == "resumed":
            done = False
    if pos is not None:
        t_last = max(t_last, float(pos["t"]))
    return {"run": run, "t": t_last if math.isfinite(t_last) else None, "position": pos, "t0": t0,
            "t_mission": None if t0 is None or not math.isfinite(t_last) else t_last - t0,
            "marks": marks, "done": done, "records": len(records)}


def read_log(path) -> list[dict]:
    """The records of a mission log (a torn last line dropped); ValueError with the file's name otherwise."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: no such mission log")
    recs = read_jsonl(p)
    if not recs:
        raise ValueError(f"{p}: the log is empty")
    return recs


# --- the recorder ---------------------------------------------------------------------------------------------
class MissionRecorder:
    """The files of one mission in ``out_dir`` (see the module docstring). ``truth``: (lat, lon) of the
    transmitter when known (simulation). ``append``: continue the files already there (a resumed mission).
    ``strategy``: where :meth:`capture_mark` reads the radio map from (``.map`` under ``.lock``, and
    ``.samples``), set before the first mark. ``position_every_s``: period of the position records."""

    def __init__(self, out_dir, *, field: Field = AFAR_FIELD, truth=None, append: bool = False,
                 readings: bool = True, position_every_s: float = 1.0, label: str = "mission"):
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.field = field
        self.truth = None if truth is None else (float(truth[0]), float(truth[1]))
        self.label = label
        self.log_path = self.out / LOG_NAME
        if append:
            repair_tail(self.log_path)
        self.log = MissionLog(self.log_path)
        self.log.observers.append(self._observe)
        self.readings = CsvLog(self.out / "readings.csv", READING_COLUMNS, append=append) if readings else None
        self.samples_csv = CsvLog(self.out / "samples.csv", SAMPLE_COLUMNS, append=append)
        self.position_every_s = float(position_every_s)
        self.strategy = None
        self.t0 = None
        self._last_pos_t = -math.inf
        self.track = []          # (t, lat, lon, alt_m) at position_every_s
        self.samples = []        # every sample (dicts)
        self.marks = {}          # mark name -> estimate record
        self.live = []
        self.n_readings = 0
        self.plots = []          # PNGs written
        self._pending = queue.SimpleQueue()
        self._lock = threading.Lock()
        self.wall0 = time.monotonic()
        self._closed = False

    # -- what happens -------------------------------------------------------------------------------------------
    def write(self, rec: dict) -> None:
        """A record of the app's own (run, fault, end, ...) into the mission log."""
        self.log.write(rec)

    def on_reading(self, r: dict) -> None:
        self.n_readings += 1
        if self.readings is not None:
            self.readings.write(r)

    def on_sample(self, s: dict) -> None:
        """A sample from the filter (for samples.csv and the pictures; the mission logs its own copy)."""
        tm = None if self.t0 is None or not _finite(s.get("t_end")) else float(s["t_end"]) - self.t0
        with self._lock:
            self.samples.append(s)
        self.samples_csv.write(dict(s, t_mission=tm))

    def on_telemetry(self, tel: dict) -> None:
        t = tel.get("t")
        if not _finite(t) or t - self._last_pos_t < self.position_every_s - 1e-9:
            return
        if not (_finite(tel.get("lat")) and _finite(tel.get("lon"))):
            return
        self._last_pos_t = float(t)
        rec = {"kind": "position", "t": float(t), "t_mission": None if self.t0 is None else float(t) - self.t0}
        for k in ("lat", "lon", "alt_m", "heading_deg", "vn_mps", "ve_mps", "vd_mps", "mode", "armed", "gps_fix"):
            if k in tel:
                rec[k] = tel[k]
        with self._lock:
            self.track.append((float(t), float(tel["lat"]), float(tel["lon"]), float(tel.get("alt_m", math.nan))))
        self.log.write(rec)

    def restore(self, records: list[dict]) -> None:
        """Take a log's path, samples and marks (a resumed mission's earlier part)."""
        for r in records:
            k = r.get("kind")
            if k == "takeoff":
                self.t0 = float(r["t0"])
            elif k == "position" and _finite(r.get("lat")):
                self.track.append((float(r["t"]), float(r["lat"]), float(r["lon"]),
                                   float(r["alt_m"]) if _finite(r.get("alt_m")) else math.nan))
                self._last_pos_t = max(self._last_pos_t, float(r["t"]))
            elif k == "sample":
                smp = {kk: v for kk, v in r.items() if kk not in ("kind", "sample_kind")}
                if r.get("sample_kind") is not None:
                    smp["kind"] = r["sample_kind"]
                self.samples.append(smp)
            elif k == "estimate":
                self._note_estimate(r)

    def _observe(self, rec: dict) -> None:
        k = rec.get("kind")
        if k == "takeoff":
            self.t0 = float(rec["t0"])
        elif k == "estimate":
            self._note_estimate(rec)
            if rec.get("mark") not in (None, "live"):
                self.capture_mark(rec)

    def _note_estimate(self, rec):
        est = {kk: v for kk, v in rec.items() if kk != "kind"}
        if self.truth is not None and _finite(est.get("lat")) and _finite(est.get("lon")):
            est["error_m"] = float(distance_m(self.truth[0], self.truth[1], est["lat"], est["lon"]))
        if est.get("mark") in (None, "live"):
            self.live.append(est)
        else:
            self.marks[est["mark"]] = est

    # -- the maps at the marks --------------------------------------------------------------------------------
    def capture_mark(self, rec: dict) -> None:
        """Read the radio map as it stands at this mark (the mission's thread calls this through the log) and
        queue its picture."""
        st = self.strategy
        layers, samples = None, None
        if st is not None:
            lock = getattr(st, "lock", None)
            if lock is not None:
                lock.acquire()
            try:
                layers = map_layers(getattr(st, "map", None))
                samples = list(getattr(st, "samples", []) or [])
            finally:
                if lock is not None:
                    lock.release()
        if samples is None:
            with self._lock:
                samples = list(self.samples)
        with self._lock:
            track = list(self.track)
        est = {k: v for k, v in rec.items() if k != "kind"}
        self._pending.put((est, layers, samples, track))

    def draw_pending(self, plot_map=None) -> list[Path]:
        """Draw the queued mark pictures with ``plot_map`` (afar_blocks.apps.plots.plot_map: matplotlib stays
        out of the core); call from one thread, e.g. the app's main loop. Without it, nothing is drawn."""
        done = []
        if plot_map is None:
            return done
        while True:
            try:
                est, layers, samples, track = self._pending.get_nowait()
            except queue.Empty:
                return done
            path = self.out / f"map_{est['mark']}.png"
            tm = est.get("t_mission", math.nan)
            err = ""
            if self.truth is not None:
                err = f", error {distance_m(self.truth[0], self.truth[1], est['lat'], est['lon']):.1f} m"
            title = f"{self.label} at {est['mark']} (t={tm:.0f} s{err})"
            tr = ([p[1] for p in track], [p[2] for p in track]) if track else None
            plot_map(path, title, self.field, layers, samples, est, self.truth, track=tr)
            self.plots.append(path)
            done.append(path)

    # -- the end ------------------------------------------------------------------------------------------------
    def estimates(self) -> dict:
        marks = sorted(self.marks.values(), key=lambda e: e.get("mark_s", math.inf))
        return {"truth": None if self.truth is None else {"lat": self.truth[0], "lon": self.truth[1]},
                "marks": marks, "live": self.live}

    def finish(self, summary: dict | None = None, plot_map=None) -> dict:
        """Draw what is pending, write estimates.json, path.geojson/.kml and summary.json, close the files.
        Returns the summary."""
        from .geoexport import default_boxes, write_path_files
        self.draw_pending(plot_map)
        est = self.estimates()
        (self.out / "estimates.json").write_text(dumps(est) + "\n")
        with self._lock:
            track = list(self.track)
        lat = [p[1] for p in track]
        lon = [p[2] for p in track]
        alt = [p[3] for p in track]
        write_path_files(self.out, "path", lat, lon, alt, estimates=est["marks"], truth=self.truth,
                         boxes=default_boxes(self.field), name=self.label)
        s = dict(summary or {})
        s.update(out=str(self.out), marks=est["marks"], truth=est["truth"], readings=self.n_readings,
                 samples=len(self.samples), plots=[str(p) for p in self.plots],
                 files=sorted({p.name for p in self.out.iterdir() if p.is_file()} | {"summary.json"}))
        (self.out / "summary.json").write_text(dumps(s) + "\n")
        self.close()
        return s

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.log.close()
        if self.readings is not None:
            self.readings.close()
        self.samples_csv.close()


def map_layers(radio_map) -> dict | None:
    """The arrays a map picture needs from a radio map (``predict(view)`` -> (mu, sigma) on
    ``views[view]``'s lat/lon grid; ``posterior()`` on ``cand_e``/``cand_n``/``grid_shape`` when it has one), or
    None without a map."""
    import numpy as np
    if radio_map is None or not hasattr(radio_map, "predict") or not hasattr(radio_map, "views"):
        return None
    views = {}
    for v in ("rover", "drone"):
        if v not in radio_map.views:
            continue
        pred = radio_map.predict(v)
        if pred is None:
            continue
        views[v] = {"lat": np.asarray(radio_map.views[v]["lat"], float),
                    "lon": np.asarray(radio_map.views[v]["lon"], float),
                    "mu": np.array(pred[0], float), "sigma": np.array(pred[1], float)}
    post = None
    if hasattr(radio_map, "posterior"):
        post = {"e": np.asarray(radio_map.cand_e, float).reshape(radio_map.grid_shape),
                "n": np.asarray(radio_map.cand_n, float).reshape(radio_map.grid_shape),
                "p": np.array(radio_map.posterior(), float)}
    return {"views": views, "posterior": post}


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
