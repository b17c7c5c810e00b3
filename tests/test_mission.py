"""The mission controller's sequencing, timing and guards, flown on the vehicle emulator (offline, through the
same geofence and MAVLink messages as the bridge). The strategies here are scripted: what they test is the
mission, not the estimator."""
import math

import pytest

from afar_blocks.core.field import AFAR_FIELD
from afar_blocks.core.geodesy import distance_m
from afar_blocks.core.mission import Leg, Mission, MissionConfig, Strategy, config_from_file
from afar_blocks.sim.direct_link import DirectLink
from afar_blocks.sim.vehicle import VehicleSim

WPS = [(35.727753, -78.696723), (35.727764, -78.697129), (35.728132, -78.696719)]


class Scripted(Strategy):
    name = "scripted"

    def __init__(self, wps=WPS, sampling="hover", hover_s=6.0, fail_after=None):
        self.wps = list(wps)
        self.sampling = sampling
        self.hover_s = hover_s
        self.samples = []
        self.refused = []
        self.calls = 0
        self.fail_after = fail_after

    def add_sample(self, s):
        self.samples.append(s)

    def next_leg(self, drone, tm):
        self.calls += 1
        if not self.wps:
            return None
        lat, lon = self.wps.pop(0)
        return Leg(lat, lon, 40.0, 315.0, self.hover_s, "scripted")

    def estimate(self, tm):
        if self.fail_after is not None and tm > self.fail_after:
            raise RuntimeError("map update failed")
        return {"lat": 35.7281, "lon": -78.6973, "sigma_m": 100.0 / (1 + len(self.samples))}

    def target_refused(self, leg, status):
        self.refused.append((leg.lat, leg.lon))


def fly(mission, *, t_max=800.0, dt=0.1, faults=None, seed=1, when=None):
    """Fly ``mission`` on the emulator; ``faults``: {time: action(link)}, ``when``: [(condition(link, veh),
    action(link))], each fired once, when its time has come or its condition first holds."""
    veh = VehicleSim("tcp:127.0.0.1:0", seed=seed, physics_hz=20)
    link = DirectLink(veh)
    faults = dict(faults or {})
    when = list(when or [])
    trace = {"status": [], "targets": [], "commands": [], "estimates": [], "controls": [], "tel": []}
    while not mission.done and link.t < t_max:
        for t_f in [t for t in faults if t <= link.t]:
            faults.pop(t_f)(link)
        for w in [w for w in when if w[0](link, veh)]:
            when.remove(w)
            w[1](link)
        tel, st = link.step(dt)
        for x in tel:
            mission.on_telemetry(x)
            trace["tel"].append(x)
        for x in st:
            mission.on_status(x)
        for kind, msg in mission.tick(link.t):
            if kind == "command":
                trace["commands"].append({**msg, "t_sent": link.t})
                link.send_command(msg)
            elif kind == "target":
                trace["targets"].append(msg)
                link.send_target(msg)
            elif kind == "control":
                trace["controls"].append(msg)
                if msg["mode"] == "hover":  # the sample filter's answer after the hover
                    mission.on_sample({"t_start": link.t, "t_end": link.t + msg["duration_s"], "accepted": True,
                                       "lat": math.nan, "lon": math.nan})
            elif kind == "estimate":
                trace["estimates"].append(msg)
            elif kind == "status":
                trace["status"].append(msg)
    return link, veh, trace


def test_full_sequence_marks_and_return():
    m = Mission(Scripted())
    link, veh, tr = fly(m)
    phases = [s["phase"] for s in tr["status"] if s["event"] == "phase"]
    assert phases == ["guided", "arm", "takeoff", "search", "return", "done"]
    assert [c["action"] for c in tr["commands"][:3]] == ["guided", "arm", "takeoff"]
    # three legs flown and sampled, at the waypoints (arrival radius 3 m + GPS error ~0.5 m)
    assert len(tr["targets"]) == 3 and len(m.strategy.samples) == 3
    for (lat, lon), sent in zip(WPS, link.sent_targets):
        assert distance_m(lat, lon, sent[0], sent[1]) < 0.02
    # marks at 180 s and 600 s after takeoff, published once each
    marks = [e for e in tr["estimates"] if e["mark"] != "live"]
    assert [e["mark"] for e in marks] == ["3min", "10min"]
    for e, want in zip(marks, (180.0, 600.0)):
        assert want <= e["t_mission"] < want + 0.2
    # the mission clock starts at takeoff: the first telemetry above 1 m
    first_up = next(x for x in tr["tel"] if x["alt_m"] > 1.0)
    assert m.t0 == pytest.approx(first_up["t"])
    # and the drone is back on the ground, disarmed, at home
    st = veh.state()
    assert st.landed and not st.armed
    assert distance_m(st.lat, st.lon, veh.home[0], veh.home[1]) < 2.0


def test_link_loss_freezes_and_resends():
    m = Mission(Scripted(wps=WPS[:2]), {"end_s": 200})
    # the link drops for 8 s while the first leg is flown (search starts ~17 s, arrival ~31 s)
    link, veh, tr = fly(m, faults={22.0: lambda lk: lk.link_down(8.0)})
    ev = [s["event"] for s in tr["status"]]
    assert "link_down" in ev and "link_up" in ev
    down = next(s["t"] for s in tr["status"] if s["event"] == "link_down")
    up = next(s["t"] for s in tr["status"] if s["event"] == "link_up")
    assert 21.9 + 3.0 <= down <= 22.1 + 3.0 + 0.2  # no telemetry (or heartbeat) for 3 s
    assert up >= 21.9 + 8.0 - 0.05
    # the target was said again after the link came back, and both legs were still flown and sampled
    assert len(tr["targets"]) == 3 and len(m.strategy.samples) == 2
    assert [e["mark"] for e in tr["estimates"] if e["mark"] != "live"] == ["3min", "10min"]


def test_refused_target_goes_back_to_the_strategy():
    from afar_blocks.core.geofence import Geofence
    s = Scripted(wps=[(35.7400, -78.6970), WPS[0]])  # the first lies 1.2 km north of the drone box

    m = Mission(s, {"end_s": 150})
    veh = VehicleSim("tcp:127.0.0.1:0", seed=2, physics_hz=20)
    link = DirectLink(veh, geofence=Geofence(AFAR_FIELD, mode="refuse"))
    while not m.done and link.t < 700:
        tel, st = link.step(0.1)
        for x in tel:
            m.on_telemetry(x)
        for x in st:
            m.on_status(x)
        for kind, msg in m.tick(link.t):
            if kind == "command":
                link.send_command(msg)
            elif kind == "target":
                res = link.send_target(msg)
                if not res["ok"]:
                    m.on_status(res)
            elif kind == "control" and msg["mode"] == "hover":
                m.on_sample({"t_start": link.t, "t_end": link.t + msg["duration_s"], "accepted": True})
    assert s.refused == [(35.7400, -78.6970)]
    assert link.sent_targets and all(AFAR_FIELD.drone_box.contains(la, lo) for la, lo, _ in link.sent_targets)
    assert len(s.samples) == 1


def test_failing_strategy_keeps_the_last_good_estimate():
    s = Scripted(fail_after=100.0)
    m = Mission(s)
    link, veh, tr = fly(m)
    marks = [e for e in tr["estimates"] if e["mark"] != "live"]
    assert [e["mark"] for e in marks] == ["3min", "10min"]
    good = [e for e in tr["estimates"] if e["mark"] == "live" and e["t_mission"] < 100]
    assert marks[0]["lat"] == good[-1]["lat"] and marks[1]["sigma_m"] == good[-1]["sigma_m"]
    assert m.errors > 0 and any(st["event"] == "error" for st in tr["status"])


def test_marks_come_even_if_the_flight_ends_early():
    m = Mission(Scripted(wps=[]), {"end_s": 30})
    link, veh, tr = fly(m, t_max=700)
    marks = [e for e in tr["estimates"] if e["mark"] != "live"]
    assert [e["mark"] for e in marks] == ["3min", "10min"]
    assert m.done
    # Landed long before 180 s (30 s of search, then RTL from over home: climb-out, loiter 5 s, 40 m down at
    # 1.5 then 0.5 m/s, about 50 s): both marks are answered on landing, said to be early, and the flight
    # (the loop above stops when the mission is done) ends there rather than at the 600-s mark.
    assert all(e["early"] and "before the" in e["reason"] and e["t_mission"] < 150 for e in marks)
    assert link.t - m.t0 < 150
    assert not veh.state().armed


def test_marks_due_during_the_flight_are_not_early():
    m = Mission(Scripted(wps=WPS[:1]), {"end_s": 200})
    link, veh, tr = fly(m, t_max=700)
    marks = {e["mark"]: e for e in tr["estimates"] if e["mark"] != "live"}
    assert "early" not in marks["3min"] and marks["3min"]["t_mission"] == pytest.approx(180.0, abs=0.2)
    assert marks["10min"]["early"] and marks["10min"]["t_mission"] < 600.0 and m.done


def test_config_overrides(tmp_path):
    p = tmp_path / "m.toml"
    p.write_text('[mission]\nsearch_alt_m = 35\nmarks_s = [120, 300]\n')
    cfg = MissionConfig.from_dict(config_from_file(p)["mission"])
    assert cfg.search_alt_m == 35 and cfg.marks_s == (120.0, 300.0) and cfg.end_time == 300.0
    with pytest.raises(ValueError, match="unknown mission setting"):
        MissionConfig.from_dict({"serch_alt": 3})
    with pytest.raises(ValueError, match="outside the limits"):
        Mission(Scripted(), {"search_alt_m": 120})
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(ValueError, match="bad.json"):
        config_from_file(tmp_path / "bad.json")


def _rtl(link):
    """Another party (the autopilot itself, or the pilot) selects RTL, mode 6."""
    from pymavlink.dialects.v20 import ardupilotmega as mav
    link.vehicle.handle_message(mav.MAVLink_command_long_message(
        1, 1, mav.MAV_CMD_DO_SET_MODE, 0, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0, 0, 0), src=(1, 1))


def test_an_rtl_during_the_climb_is_never_fought_and_the_vehicle_is_not_armed_again():
    """A GCS failsafe (or the pilot) switches to RTL while the vehicle climbs to the search altitude (seen on the
    emulator: the mission then took the landing for ArduPilot's auto-disarm, armed again and took off again, over
    and over). The mission must yield as it does in the search: no command after the RTL, never armed again once
    down, and both marks given (the last early, once it has landed)."""
    m = Mission(Scripted(), {"marks_s": [30.0, 600.0]})
    state = {"t_rtl": None}

    def climbing(link, veh):
        st = veh.state()
        return st.armed and 8.0 < st.alt_m < 20.0   # well under the 40-m search altitude: still climbing

    def rtl(link):
        state["t_rtl"] = link.t
        _rtl(link)
    link, veh, tr = fly(m, t_max=400.0, when=[(climbing, rtl)])
    assert state["t_rtl"] is not None and m.phase == "done", m.phase
    t_rtl = state["t_rtl"]
    assert [s["mode"] for s in tr["status"] if s.get("event") == "takeover"] == ["RTL"]
    after = [c for c in tr["commands"] if c["t_sent"] > t_rtl + 0.5]   # what was in flight at the RTL aside
    assert not after, after
    t_down = min(x["t"] for x in tr["tel"] if x["t"] > t_rtl and not x.get("armed"))   # disarmed by the RTL
    assert not any(x.get("armed") for x in tr["tel"] if x["t"] > t_down)   # and never armed again
    assert not tr["targets"]   # the search never started
    st = veh.state()
    assert not st.armed and st.alt_m < 1.0
    assert len(m.marks_done) == 2 and m.marks_done[600.0].get("early")  # (the 30-s one came during the RTL)


def test_the_autopilots_own_rtl_is_never_fought():
    """ArduPilot's fence breach or GCS failsafe switches GUIDED -> RTL by itself (the fence and gcs-failsafe SITL
    captures). The mission must not ask for GUIDED again (that would undo the failsafe): it yields, sends no
    more commands or targets, and the vehicle comes home and lands under the autopilot; the marks still come."""
    m = Mission(Scripted(), {"marks_s": [30.0, 600.0]})
    state = {"t_rtl": None}

    def at_search(link):
        state["t_rtl"] = link.t
        _rtl(link)
    # first reach the search, then the RTL: a fault callback fires once its time has come
    link, veh, tr = fly(m, t_max=900.0, faults={120.0: at_search})
    assert state["t_rtl"] is not None and m.phase == "done", m.phase
    t_rtl = state["t_rtl"]
    after = [c for c in tr["commands"] if c["t_sent"] > t_rtl]
    takeover = [s for s in tr["status"] if s.get("event") == "takeover"]
    assert takeover and takeover[0]["mode"] == "RTL"
    t_take = takeover[0]["t"]
    assert t_take - t_rtl < 2.0  # seen at the next telemetry (10 Hz) or heartbeat (1 Hz)
    modes_after = {x.get("mode") for x in tr["tel"] if x["t"] > t_take + 1.0}
    assert "GUIDED" not in modes_after, modes_after  # never taken back
    assert not after, after  # no GUIDED, no RTL/LAND of ours: nothing at all
    st = veh.state()
    assert not st.armed and st.alt_m < 1.0  # landed and disarmed by the autopilot's RTL
    assert distance_m(st.lat, st.lon, AFAR_FIELD.launch[0], AFAR_FIELD.launch[1]) < 10.0  # RTL: at home
    assert len(m.marks_done) == 2  # both marks, the second answered early from what was measured
