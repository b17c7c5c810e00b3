"""The mission controller: from the ground to the two estimates and back (no GNU Radio, no threads).

:class:`Mission` is an event-driven state machine. Feed it what happens (:meth:`on_telemetry`,
:meth:`on_sample`, :meth:`on_status`) and call :meth:`tick` with the mission clock; it answers with actions in
its outbox (:meth:`drain`): ``command`` and ``target`` dicts for the autopilot bridge, ``control`` dicts for the
sample filter, ``estimate``, ``map`` and ``status`` dicts for the monitors and the log. The same object runs in
the ``mission_control`` GNU Radio block, in the reading-level Monte Carlo and in tests.

Phases: ``preflight`` (wait for the link, a 3D fix and, when the bridge says, ``ready``) -> ``guided`` -> ``arm`` -> ``takeoff`` (the mission
timer starts when the drone first climbs above 1 m, as the AFAR records define takeoff) -> ``search`` (legs
from the strategy: fly to a target, optionally hover for a sample, ask for the next) -> ``return`` (RTL or land
once the last mark is past) -> ``done``. Estimates are published with mark ``"3min"``/``"10min"`` when the
mission clock passes 180 s and 600 s, whatever the phase: an estimate is always given at each mark. A mission
that is done before a mark (a shorter search, ``end_s``) answers the marks still due at once, from what was
measured, with ``early: true`` and a ``reason`` in the estimate; :attr:`Mission.done` then holds.

Where the search goes is the strategy's business (:class:`Strategy`: the paper preset, our default, a
lawnmower); the mission only sequences, times and guards:

- link lost (a ``link`` status, or no telemetry for ``link_timeout_s``): no new commands or targets, leg timers
  frozen; on return the current target is sent again;
- a target refused by the geofence: the strategy is told, and asked for another leg;
- a strategy that raises (a failed map update): logged as an ``error`` status, the last good estimate is kept,
  and the drone holds where it is until the strategy answers again;
- no accepted sample for a long time: the strategy decides (the paper's threshold grows; ours flies on).
"""
from __future__ import annotations

import math
import traceback
from dataclasses import asdict, dataclass, field, fields, replace

from .field import AFAR_FIELD, Field
from .geodesy import distance_m

MARK_NAMES = {180.0: "3min", 600.0: "10min"}


def mark_name(mark_s: float) -> str:
    return MARK_NAMES.get(float(mark_s), f"{mark_s:g}s")


@dataclass
class Leg:
    """One step of the search: fly to (lat, lon, alt_m) facing heading_deg (NaN: the autopilot's choice),
    then hover ``hover_s`` seconds for a sample (0: none). ``replan_s``: ask the strategy again after this long
    even if not there yet (0: only on arrival)."""

    lat: float
    lon: float
    alt_m: float
    heading_deg: float = math.nan
    hover_s: float = 0.0
    reason: str = ""
    speed_mps: float = math.nan
    replan_s: float = 0.0

    def target(self, speed_mps: float) -> dict:
        return {"lat": float(self.lat), "lon": float(self.lon), "alt_m": float(self.alt_m),
                "heading_deg": float(self.heading_deg),
                "speed_mps": float(self.speed_mps if math.isfinite(self.speed_mps) else speed_mps),
                "reason": self.reason}


class Strategy:
    """What a search strategy provides to the mission (subclass it, or duck-type it).

    ``sampling`` is ``"hover"`` (samples only while hovering at a leg's end) or ``"continuous"`` (the filter
    bins readings all along the path)."""

    name = "strategy"
    sampling = "continuous"
    bin_s = 1.0

    def start(self, mission: "Mission") -> None:
        """Called once when the search begins (the drone is at altitude)."""

    def add_sample(self, sample: dict) -> None:
        raise NotImplementedError

    def next_leg(self, drone: dict, t_mission: float) -> Leg | None:
        raise NotImplementedError

    def estimate(self, t_mission: float) -> dict:
        """{lat, lon, sigma_m} of the transmitter."""
        raise NotImplementedError

    def snapshot(self, t_mission: float) -> dict | None:
        """A ``map`` message for monitors, or None."""
        return None

    def target_refused(self, leg: Leg, status: dict) -> None:
        """The geofence refused a leg's target."""

    def state(self) -> dict:
        """Anything worth logging about the strategy's state (small)."""
        return {}


@dataclass
class MissionConfig:
    search_alt_m: float = 40.0
    speed_mps: float = 5.0
    marks_s: tuple = (180.0, 600.0)
    end_s: float | None = None          # return after this mission time (default: the last mark)
    end_action: str = "rtl"             # rtl | land | hold
    arrive_m: float = 3.0               # horizontal arrival radius
    arrive_alt_m: float = 3.0
    takeoff_alt_frac: float = 0.92      # climb considered done at this fraction of the search altitude
    command_retry_s: float = 4.0        # resend a command whose effect has not been observed
    link_timeout_s: float = 3.0         # no telemetry for this long: treat the link as down
    leg_slack_s: float = 25.0           # leg timeout = distance / speed * 1.5 + this
    hover_grace_s: float = 4.0          # wait this long past a hover for its sample before moving on
    live_every_s: float = 10.0          # live estimates
    map_every_s: float = 15.0           # map snapshots
    hold_retry_s: float = 2.0           # ask a failing/empty strategy again after this long
    require_gps: bool = True

    @classmethod
    def from_dict(cls, d: dict | None) -> "MissionConfig":
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        bad = sorted(set(d) - known)
        if bad:
            raise ValueError(f"unknown mission setting(s): {', '.join(bad)} (known: {', '.join(sorted(known))})")
        if "marks_s" in d:
            d["marks_s"] = tuple(float(v) for v in d["marks_s"])
        cfg = cls(**d)
        if cfg.end_action not in ("rtl", "land", "hold"):
            raise ValueError("end_action must be rtl, land or hold")
        if not cfg.marks_s or any(m <= 0 for m in cfg.marks_s):
            raise ValueError("marks_s must be positive times")
        return cfg

    @property
    def end_time(self) -> float:
        return float(self.end_s) if self.end_s is not None else max(self.marks_s)


PHASES = ("preflight", "guided", "arm", "takeoff", "search", "return", "done")
RETURN_MODES = ("RTL", "LAND", "SMART_RTL")  # the vehicle is coming back and down by itself


class Mission:
    def __init__(self, strategy: Strategy, config: MissionConfig | dict | None = None, field: Field = AFAR_FIELD,
                 log=None):
        self.strategy = strategy
        self.cfg = config if isinstance(config, MissionConfig) else MissionConfig.from_dict(config)
        if not field.alt_min_m <= self.cfg.search_alt_m <= field.alt_max_m:
            raise ValueError(f"search altitude {self.cfg.search_alt_m} m is outside the limits "
                             f"{field.alt_min_m}..{field.alt_max_m} m")
        self.field = field
        self.log = log  # a JsonLinesWriter (or anything with write(dict)), or None
        self.phase = "preflight"
        self.t = -math.inf
        self.t0 = None                   # mission-clock time of takeoff
        self.tel = None
        self.link_up = True
        self._last_tel_t = None
        self._cmd_sent = {}              # action -> time last sent
        self.leg: Leg | None = None
        self.leg_state = None            # flying | hovering
        self._leg_t = 0.0                # time the leg started (excluding link-down time)
        self._leg_frozen = 0.0
        self._leg_deadline = math.inf
        self._hover_until = None
        self._hover_id = 0
        self._hold_until = -math.inf
        self._target_sent = None
        self.marks_done = {}
        self._last_live = -math.inf
        self._last_map = -math.inf
        self.last_estimate = None
        self.samples_in = 0
        self.samples_accepted = 0
        self.errors = 0
        self.legs = 0
        self._out = []
        self._started_search = False
        self._returned = False
        self._yielded = None             # the mode the vehicle left GUIDED for (not asked by us), if it did

    # -- inputs ------------------------------------------------------------------------------------------------
    @property
    def t_mission(self) -> float | None:
        return None if self.t0 is None else self.t - self.t0

    def on_telemetry(self, tel: dict) -> None:
        self.tel = tel
        self._last_tel_t = tel.get("t", self.t)
        if self.t0 is None and self.phase in ("arm", "takeoff") and _finite(tel.get("alt_m")) \
                and tel["alt_m"] > 1.0 and tel.get("armed", True):
            self.t0 = float(tel["t"])
            self._emit("status", self._status("takeoff", f"airborne: mission clock starts at t={self.t0:.2f}"))
            self._log({"kind": "takeoff", "t0": self.t0})

    def on_sample(self, sample: dict) -> None:
        self.samples_in += 1
        if sample.get("accepted"):
            self.samples_accepted += 1
        # the sample's own "kind" (measured, censored, ...) must not overwrite the record's
        rec = {k: v for k, v in sample.items() if k != "kind"}
        self._log({"kind": "sample", "t_mission": self._tm(), "sample_kind": sample.get("kind"), **rec})
        try:
            self.strategy.add_sample(sample)
        except Exception as exc:  # a failed map update: keep the last good one
            self._error("add_sample", exc)
        if self.leg_state == "hovering" and sample.get("t_end", -math.inf) >= (self._hover_until or math.inf) - 0.5:
            self._finish_leg("sampled")

    def on_status(self, status: dict) -> None:
        ev = status.get("event")
        if ev == "link":
            up = bool(status.get("up", status.get("ok")))
            if up != self.link_up:
                self._set_link(up, status.get("detail", ""))
        elif ev == "target" and status.get("result") in ("refused", "not_taken") and self.leg is not None:
            self._log({"kind": "target_refused", "t_mission": self._tm(), "status": status})
            try:
                self.strategy.target_refused(self.leg, status)
            except Exception as exc:
                self._error("target_refused", exc)
            self.leg = None
            self.leg_state = None

    # -- the clock ---------------------------------------------------------------------------------------------
    def tick(self, t: float) -> list:
        """Advance to mission-clock time ``t``; returns (and clears) the outbox."""
        self.t = float(t)
        if self._last_tel_t is not None and self.link_up and self.t - self._last_tel_t > self.cfg.link_timeout_s:
            self._set_link(False, f"no telemetry for {self.t - self._last_tel_t:.1f} s")
        elif not self.link_up and self._last_tel_t is not None and self.t - self._last_tel_t < 1.0 \
                and self._link_reason == "telemetry":
            self._set_link(True, "telemetry again")
        getattr(self, f"_phase_{self.phase}")()
        self._marks()
        return self.drain()

    def drain(self) -> list:
        out, self._out = self._out, []
        return out

    @property
    def done(self) -> bool:
        """Landed (or holding) with every mark given: the marks come even if the flight ended early."""
        return self.phase == "done" and len(self.marks_done) == len(self.cfg.marks_s)

    # -- phases ------------------------------------------------------------------------------------------------
    def _phase_preflight(self):
        tel = self.tel
        if tel is None or not self.link_up:
            return
        if self.cfg.require_gps and not (tel.get("gps_ok", tel.get("gps_fix", 0) >= 3) and _finite(tel.get("lat"))):
            return
        if not tel.get("ready", True) and not tel.get("armed"):
            return  # the bridge judges the vehicle not ready to arm yet (EKF, pre-arm checks, its fence setup)
        # On the ground or already flying (a resumed mission): either way, GUIDED first.
        self._set_phase("guided")

    def _phase_guided(self):
        if self.tel is not None and self.tel.get("mode") == "GUIDED":
            flying = self.tel.get("armed") and _finite(self.tel.get("alt_m")) and self.tel["alt_m"] > 1.0
            self._set_phase("search" if flying and self.t0 is not None else ("takeoff" if flying else "arm"))
            return
        self._command("guided")

    def _phase_arm(self):
        if self.tel is not None and self.tel.get("armed"):
            self._set_phase("takeoff")
            self._command("takeoff", alt_m=self.cfg.search_alt_m, force=True)
            return
        if self.tel is not None and self.tel.get("mode") != "GUIDED":
            self._set_phase("guided")
            return
        self._command("arm")

    def _phase_takeoff(self):
        tel = self.tel
        if tel is None:
            return
        mode = tel.get("mode")
        if tel.get("armed") and mode not in (None, "GUIDED") and _finite(tel.get("alt_m")) and tel["alt_m"] > 1.0:
            # airborne (so the mission clock runs), and out of GUIDED before the search: the autopilot's failsafe
            # or fence, or the pilot, has the vehicle during the climb. Yield as in the search: re-arming after
            # its RTL or LAND would take off again against it (seen on the emulator: a GCS failsafe's RTL in the
            # climb, the landing, then the mission arming and taking off anew, again and again)
            self._yield("the climb", mode)
            return
        if not tel.get("armed") and (not _finite(tel.get("alt_m")) or tel["alt_m"] < 1.0):
            self._set_phase("arm")  # disarmed on the ground (ArduPilot's auto-disarm): start again
            return
        if _finite(tel.get("alt_m")) and tel["alt_m"] >= self.cfg.takeoff_alt_frac * self.cfg.search_alt_m:
            if self.t0 is None:
                self.t0 = float(tel["t"])
            self._set_phase("search")
            return
        if not _finite(tel.get("alt_m")) or tel["alt_m"] < 1.0:
            self._command("takeoff", alt_m=self.cfg.search_alt_m)

    def _phase_search(self):
        tm = self._tm()
        if not self._started_search:
            self._started_search = True
            try:
                self.strategy.start(self)
            except Exception as exc:
                self._error("start", exc)
            if self.strategy.sampling == "continuous":
                self._control({"mode": "continuous"})
        if tm >= self.cfg.end_time:
            self._set_phase("return")
            return
        if not self.link_up or self.tel is None:
            return
        mode = self.tel.get("mode")
        if mode is not None and mode != "GUIDED":
            # The autopilot's own fence or failsafe, or the pilot, took the vehicle out of GUIDED: never fight
            # it (asking for GUIDED again would undo a fence breach's or a lost link's RTL). The search ends;
            # the vehicle comes back under the autopilot's (or the pilot's) control, and the marks still come.
            self._yield("the search", mode)
            return
        if self.leg is None:
            if self.t < self._hold_until:
                return
            self._new_leg(tm)
            return
        drone = self._drone()
        if self.leg_state == "flying":
            d = float(distance_m(drone["lat"], drone["lon"], self.leg.lat, self.leg.lon)) \
                if _finite(drone.get("lat")) else math.inf
            dz = abs(drone.get("alt_m", math.nan) - self.leg.alt_m)
            elapsed = self._leg_elapsed()
            if d <= self.cfg.arrive_m and (not _finite(dz) or dz <= self.cfg.arrive_alt_m):
                if self.leg.hover_s > 0:
                    self._hover_id += 1
                    self._hover_until = self.t + self.leg.hover_s
                    self.leg_state = "hovering"
                    self._control({"mode": "hover", "duration_s": float(self.leg.hover_s), "t_start": self.t,
                                   "id": self._hover_id})
                else:
                    self._finish_leg("arrived")
            elif self.leg.replan_s > 0 and elapsed >= self.leg.replan_s:
                self._finish_leg("replan")
            elif elapsed > self._leg_deadline:
                self._finish_leg("timeout")
        elif self.leg_state == "hovering":
            if self.t > self._hover_until + self.cfg.hover_grace_s:
                self._finish_leg("hover_timeout")

    def _yield(self, during: str, mode: str):
        """The vehicle is someone else's (``mode`` is not GUIDED): log the takeover and send no more commands;
        the return phase waits for the landing and the marks still come."""
        self._yielded = mode
        self._emit("status", self._status("takeover", f"the vehicle left GUIDED for {mode} during {during}: "
                                                      "the mission yields to the autopilot (or the pilot) and "
                                                      "sends no more commands", mode=mode))
        self._log({"kind": "takeover", "t": self.t, "t_mission": self._tm(), "mode": mode})
        self._set_phase("return")

    def _phase_return(self):
        if not self._returned:
            self._returned = True
            self.leg = None
            self._control({"mode": "off"})
            if self.cfg.end_action == "hold" and self._yielded is None:  # never after a takeover
                self._command("hold", force=True)
                self._set_phase("done")
                return
        tel = self.tel
        if tel is not None and not tel.get("armed") and (not _finite(tel.get("alt_m")) or tel["alt_m"] < 1.0):
            self._set_phase("done")
            return
        if self._yielded is not None:
            return  # the autopilot or the pilot has the vehicle: wait for it to land, command nothing
        if self.link_up:
            want = "RTL" if self.cfg.end_action == "rtl" else "LAND"
            # already coming back on the autopilot's own decision (a failsafe's LAND, say): leave it so
            if tel is None or tel.get("mode") not in (want, *RETURN_MODES):
                self._command(self.cfg.end_action)

    def _phase_done(self):
        pass

    # -- legs --------------------------------------------------------------------------------------------------
    def _new_leg(self, tm):
        try:
            leg = self.strategy.next_leg(self._drone(), tm)
        except Exception as exc:
            self._error("next_leg", exc)
            leg = None
        if leg is None:
            self._hold_until = self.t + self.cfg.hold_retry_s
            return
        leg = replace(leg, alt_m=float(leg.alt_m) if _finite(leg.alt_m) else self.cfg.search_alt_m)
        self.leg = leg
        self.legs += 1
        self.leg_state = "flying"
        self._leg_t = self.t
        self._leg_frozen = 0.0
        drone = self._drone()
        d = float(distance_m(drone["lat"], drone["lon"], leg.lat, leg.lon)) if _finite(drone.get("lat")) else 300.0
        speed = leg.speed_mps if _finite(leg.speed_mps) else self.cfg.speed_mps
        self._leg_deadline = d / max(speed, 0.5) * 1.5 + self.cfg.leg_slack_s
        self._send_target()

    def _send_target(self):
        tgt = self.leg.target(self.cfg.speed_mps)
        self._target_sent = self.t
        self._emit("target", tgt)
        self._log({"kind": "target", "t_mission": self._tm(), **tgt})

    def _finish_leg(self, why):
        self._log({"kind": "leg_done", "t_mission": self._tm(), "why": why, "reason": self.leg.reason if self.leg else ""})
        self.leg = None
        self.leg_state = None
        self._hover_until = None
        if self.phase == "search" and self.link_up and self._tm() < self.cfg.end_time:
            self._new_leg(self._tm())

    def _leg_elapsed(self) -> float:
        return self.t - self._leg_t - self._leg_frozen

    # -- marks and estimates -----------------------------------------------------------------------------------
    def _safe_estimate(self, tm) -> dict:
        try:
            est = self.strategy.estimate(tm)
            if not (_finite(est.get("lat")) and _finite(est.get("lon"))):
                raise ValueError(f"strategy gave a non-finite estimate {est}")
            self.last_estimate = est
            return est
        except Exception as exc:
            self._error("estimate", exc)
            if self.last_estimate is not None:
                return dict(self.last_estimate, stale=True)
            lat, lon = self.field.rover_box.centre
            w, h = self.field.rover_box.size_m()
            return {"lat": lat, "lon": lon, "sigma_m": math.hypot(w, h) / math.sqrt(12), "stale": True}

    def _marks(self):
        tm = self._tm()
        if tm is None:
            return
        for mark in self.cfg.marks_s:
            # Once the mission is done (landed, or holding), nothing more will be measured: the marks still to
            # come are answered at once from what was, and say so, rather than after minutes on the ground.
            early = self.phase == "done" and tm < mark
            if mark not in self.marks_done and (tm >= mark or early):
                est = self._safe_estimate(mark)
                msg = {"t_mission": float(tm), "lat": float(est["lat"]), "lon": float(est["lon"]),
                       "sigma_m": float(est.get("sigma_m", math.nan)), "mark": mark_name(mark), "mark_s": float(mark),
                       "samples": self.samples_in, "accepted": self.samples_accepted}
                if math.isfinite(float(est.get("expected_error_m", math.nan))):
                    msg["expected_error_m"] = float(est["expected_error_m"])  # E[distance] under the posterior
                if early:
                    msg.update(early=True, reason=f"mission done at {tm:.1f} s, before the {mark:g}-s mark: "
                                                  "the estimate from what was measured")
                self.marks_done[mark] = msg
                self._emit("estimate", msg)
                self._log({"kind": "estimate", **msg})
        if self.phase in ("search", "return") and tm - self._last_live >= self.cfg.live_every_s:
            self._last_live = tm
            est = self._safe_estimate(tm)
            msg = {"t_mission": float(tm), "lat": float(est["lat"]), "lon": float(est["lon"]),
                   "sigma_m": float(est.get("sigma_m", math.nan)), "mark": "live"}
            self._emit("estimate", msg)
            self._log({"kind": "estimate", **msg})
        if self.phase == "search" and tm - self._last_map >= self.cfg.map_every_s:
            self._last_map = tm
            try:
                snap = self.strategy.snapshot(tm)
            except Exception as exc:
                self._error("snapshot", exc)
                snap = None
            if snap:
                self._emit("map", snap)

    # -- helpers -----------------------------------------------------------------------------------------------
    def _tm(self):
        return None if self.t0 is None else self.t - self.t0

    def _drone(self) -> dict:
        tel = self.tel or {}
        return {"lat": tel.get("lat", math.nan), "lon": tel.get("lon", math.nan),
                "alt_m": tel.get("alt_m", math.nan), "heading_deg": tel.get("heading_deg", math.nan),
                "t": tel.get("t", self.t)}

    def _command(self, action, force=False, **kw):
        last = self._cmd_sent.get(action, -math.inf)
        if not self.link_up:
            return
        if not force and self.t - last < self.cfg.command_retry_s:
            return
        self._cmd_sent[action] = self.t
        cmd = {"action": action, "alt_m": float(kw.get("alt_m", math.nan))}
        self._emit("command", cmd)
        self._log({"kind": "command", "t": self.t, **cmd})

    def _control(self, ctl):
        self._emit("control", ctl)
        self._log({"kind": "control", "t": self.t, **ctl})

    _link_reason = ""

    def _set_link(self, up: bool, detail: str):
        self.link_up = up
        self._link_reason = "" if up else ("telemetry" if detail.startswith("no telemetry") else "status")
        self._emit("status", self._status("link_up" if up else "link_down", detail))
        if not up:
            self._down_at = self.t
        else:
            if self.leg is not None and self.leg_state == "flying":
                self._leg_frozen += self.t - getattr(self, "_down_at", self.t)
                self._send_target()  # the bridge holds only the newest; say it again to be sure

    def _set_phase(self, phase):
        if phase != self.phase:
            old, self.phase = self.phase, phase
            self._emit("status", self._status("phase", f"{old} -> {phase}", phase=phase))
            self._log({"kind": "phase", "t": self.t, "t_mission": self._tm(), "from": old, "to": phase})

    def _status(self, event, detail, **kw):
        return {"t": self.t, "source": "mission", "event": event, "detail": detail,
                "t_mission": self._tm(), "phase": self.phase, "marks_s": list(self.cfg.marks_s), **kw}

    def _error(self, where, exc):
        self.errors += 1
        self._emit("status", self._status("error", f"strategy.{where}: {type(exc).__name__}: {exc}"))
        self._log({"kind": "error", "t": self.t, "where": where, "error": repr(exc),
                   "trace": traceback.format_exc(limit=4)})

    def _emit(self, kind, msg):
        self._out.append((kind, msg))

    def _log(self, rec):
        if self.log is not None:
            self.log.write(rec)

    # -- summary and resume ------------------------------------------------------------------------------------
    def summary(self) -> dict:
        return {"phase": self.phase, "t0": self.t0, "t_mission": self._tm(), "samples": self.samples_in,
                "accepted": self.samples_accepted, "legs": self.legs, "errors": self.errors,
                "estimates": [self.marks_done[m] for m in sorted(self.marks_done)], "strategy": self.strategy.name}

    def restore(self, records: list[dict]) -> int:
        """Continue a mission from its log (records of a JSON-lines mission log, in order): the takeoff time,
        the samples (fed to the strategy again), the marks already given. Returns the number of samples
        restored. The phase restarts at ``preflight``: the mission takes the vehicle over in GUIDED where it
        is (already flying: straight back to the search)."""
        n = 0
        for rec in records:
            kind = rec.get("kind")
            if kind == "takeoff":
                self.t0 = float(rec["t0"])
            elif kind == "sample":
                s = {k: v for k, v in rec.items() if k not in ("kind", "t_mission", "sample_kind")}
                if rec.get("sample_kind") is not None:
                    s["kind"] = rec["sample_kind"]
                self.samples_in += 1
                self.samples_accepted += bool(s.get("accepted"))
                try:
                    self.strategy.add_sample(s)
                except Exception as exc:
                    self._error("add_sample", exc)
                n += 1
            elif kind == "estimate" and rec.get("mark") not in (None, "live"):
                self.marks_done[float(rec["mark_s"])] = {k: v for k, v in rec.items() if k != "kind"}
        if self.t0 is not None:
            self._started_search = False
        self._log({"kind": "resumed", "samples": n, "t0": self.t0, "marks_done": sorted(self.marks_done)})
        return n


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def config_from_file(path) -> dict:
    """Settings from a JSON or TOML file: {"mission": {...}, "strategy": {...}, "filter": {...}, ...}."""
    import json
    from pathlib import Path
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ValueError(f"{p}: cannot read config ({exc})") from exc
    try:
        if p.suffix.lower() == ".toml":
            import tomllib
            cfg = tomllib.loads(text)
        else:
            cfg = json.loads(text)
    except Exception as exc:
        raise ValueError(f"{p}: not valid {'TOML' if p.suffix.lower() == '.toml' else 'JSON'} ({exc})") from exc
    if not isinstance(cfg, dict):
        raise ValueError(f"{p}: the config must be a table/object of sections")
    return cfg
