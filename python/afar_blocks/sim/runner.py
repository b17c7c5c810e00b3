"""One closed-loop mission on the reading-level twin, offline and deterministic (the Monte Carlo's unit).

The same parts as a real flight, minus GNU Radio and sockets: the vehicle emulator stepped offline behind a
:class:`~afar_blocks.sim.direct_link.DirectLink` (the bridge's geofence and telemetry conversion), the
reading-level twin (:class:`~afar_blocks.sim.twin_readings.ReadingTwin`) evaluated at the drone's true state,
the sample filter, and the mission controller with its strategy. Time advances in steps of ``dt`` (0.1 s, about
three PN periods); everything is seeded, so a (seed, strategy) pair always flies the same mission.

Faults (``faults``: dicts with ``kind`` and ``t`` on the simulation clock, takeoff being ~3 s in):
``{"kind": "gps_dropout", "t": 120, "duration_s": 10}``, ``{"kind": "link_down", "t": 200, "duration_s": 5}``,
``{"kind": "interference", "t": 300, "duration_s": 8, "inr_db": 30}``, ``{"kind": "gap", "t": 400,
"n_samples": 200000}``.
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..core.field import AFAR_FIELD, Field
from ..core.geodesy import distance_m
from ..core.mission import Mission, MissionConfig
from ..core.sample_filter import SampleFilter, filter_config
from .channel import AfarChannel
from .channels import channel_name, make_channel
from .direct_link import DirectLink
from .twin_readings import ReadingTwin
from .vehicle import VehicleSim

FAULT_KINDS = ("gps_dropout", "link_down", "interference", "gap")


def draw_rover(seed: int, field: Field = AFAR_FIELD) -> tuple[float, float]:
    """A rover position drawn uniformly in the rover box (the seed's own stream)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xA5A5]))
    b = field.rover_box
    return (float(rng.uniform(b.lat_min, b.lat_max)), float(rng.uniform(b.lon_min, b.lon_max)))


def run_mission(strategy, *, rover, seed: int = 0, field: Field = AFAR_FIELD, mission_cfg=None,
                filter_preset: str = "default", filter_overrides: dict | None = None,
                channel_overrides: dict | None = None, channel=None, faults=(), log=None, dt: float = 0.1,
                physics_hz: float = 20.0, t_max: float | None = None, keep_samples: bool = True,
                path_hz: float = 1.0, batch_s: float = 1.0, publish=None) -> dict:
    """Fly one mission; returns a JSON-able dict: the estimates at the marks with their errors, the path flown
    (``path_hz``), the samples (when ``keep_samples``), counters and wall time. ``channel``: the channel model
    (a name of ``sim.channels.CHANNELS``, ``module:Class``, or a config section ``{model: ..., parameters}``;
    default the calibrated ``afar``); ``channel_overrides``: its parameters (for ``afar``: overrides).

    ``publish``: an optional ``publish(topic, msg)`` (a :class:`~afar_blocks.core.publisher.JsonPublisher`'s)
    given what the IQ-level flowgraph publishes, on the same topics: telemetry, status (the link's and the
    mission's), sample, estimate, map and target."""
    wall0 = time.perf_counter()
    cfg = mission_cfg if isinstance(mission_cfg, MissionConfig) else MissionConfig.from_dict(mission_cfg)
    for f in faults:
        if f.get("kind") not in FAULT_KINDS:
            raise ValueError(f"unknown fault {f!r} (kinds: {', '.join(FAULT_KINDS)})")
    frame = field.frame
    rover_e, rover_n = (float(v) for v in frame.to_en(rover[0], rover[1]))
    if channel is None:
        channel = AfarChannel((rover_e, rover_n), overrides=channel_overrides, seed=int(seed), frame=frame)
    else:
        channel = make_channel(channel, (rover_e, rover_n), seed=int(seed), frame=frame, params=channel_overrides)
    twin = ReadingTwin(channel)
    for f in faults:
        if f["kind"] == "interference":
            twin.add_interference(float(f["t"]), float(f["duration_s"]), float(f.get("inr_db", 30.0)))
        elif f["kind"] == "gap":
            twin.add_gap(float(f["t"]), int(f["n_samples"]))
    veh = VehicleSim("tcp:127.0.0.1:0", seed=int(seed), physics_hz=physics_hz,
                     home=(field.launch[0], field.launch[1], 100.0, 0.0))
    link = DirectLink(veh)
    filt = SampleFilter(filter_config(filter_preset, filter_overrides))
    mission = Mission(strategy, cfg, field=field, log=log)
    home_e, home_n = (float(v) for v in frame.to_en(field.launch[0], field.launch[1]))
    pending = sorted((f for f in faults if f["kind"] in ("gps_dropout", "link_down")), key=lambda f: f["t"])

    t_max = t_max if t_max is not None else cfg.end_time + 400.0
    samples = []
    path = []
    next_path = 0.0
    estimates = []
    st = veh.state()
    states = [(link.t, home_e + st.east_m, home_n + st.north_m, st.alt_m, st.heading_deg, st.pitch_deg, st.roll_deg)]
    tel_batch = []
    t_read = 0.0
    next_batch = batch_s
    while not mission.done and link.t < t_max:
        while pending and pending[0]["t"] <= link.t:
            f = pending.pop(0)
            if f["kind"] == "gps_dropout":
                veh.gps_dropout(float(f["duration_s"]))
            else:
                link.link_down(float(f["duration_s"]))
        tel, status = link.step(dt)
        st = veh.state()
        now = link.t
        states.append((now, home_e + st.east_m, home_n + st.north_m, st.alt_m, st.heading_deg, st.pitch_deg,
                       st.roll_deg))
        for x in tel:
            if x.get("gps_ok", True):  # positions without a 3D fix are flagged: not used for readings
                tel_batch.append((x["t"], x["lat"], x["lon"], x["alt_m"]))
            mission.on_telemetry(x)
            if publish is not None:
                publish("telemetry", x)
        if now >= next_batch:
            # The sounder's readings of the PN periods that ended since the last batch, at the drone's true
            # state (interpolated between physics steps), and the telemetry of that time, to the filter in
            # one go (the per-call cost of the numpy twin is what sets the batch: 1 s, a sample bin).
            next_batch = now + batch_s
            tr = twin.times(t_read, now)
            t_read = now
            if tel_batch:
                a = np.array(tel_batch)
                tel_batch = []
                _deliver(filt.add_telemetry(a[:, 0], a[:, 1], a[:, 2], a[:, 3]), mission, samples, keep_samples,
                         publish)
            if tr.size:
                sa = np.array(states)
                e, n, alt, pitch, roll = (np.interp(tr, sa[:, 0], sa[:, k]) for k in (1, 2, 3, 5, 6))
                yaw = np.degrees(np.unwrap(np.radians(sa[:, 4])))
                yaw = np.interp(tr, sa[:, 0], yaw) % 360.0
                r = twin.readings(tr, e, n, alt, yaw, pitch, roll)
                if r["t"].size:
                    _deliver(filt.add_readings(r["t"], r["power_db"], r["quality_db"]), mission, samples,
                             keep_samples, publish)
            states = states[-1:]
        for s_ in status:
            mission.on_status(s_)
            if publish is not None:
                publish("status", s_)
        for kind, msg in mission.tick(now):
            if publish is not None and kind in _PUBLISHED:
                publish(kind, msg)
            if kind == "command":
                res = link.send_command(msg)
                if publish is not None:
                    publish("status", res)  # as the bridge reports what became of it
                if not res["ok"]:
                    mission.on_status(res)
            elif kind == "target":
                res = link.send_target(msg)
                if publish is not None:
                    publish("status", res)  # as the bridge reports what became of it
                if not res["ok"]:
                    mission.on_status(res)
            elif kind == "control":
                _deliver(filt.control(msg), mission, samples, keep_samples, publish)
            elif kind == "estimate":
                estimates.append(msg)
        if now >= next_path:
            next_path = now + 1.0 / path_hz
            path.append((now, st.lat, st.lon, st.alt_m, mission.t_mission if mission.t0 is not None else None))
    truth = (float(rover[0]), float(rover[1]))
    marks = {}
    for m in mission.marks_done.values():
        marks[m["mark"]] = dict(m, error_m=float(distance_m(truth[0], truth[1], m["lat"], m["lon"])))
    return {
        "seed": int(seed), "strategy": getattr(strategy, "name", type(strategy).__name__),
        "rover": {"lat": truth[0], "lon": truth[1]}, "rover_in_drone_box": bool(field.drone_box.contains(*truth)),
        "marks": marks, "t0": mission.t0, "phase": mission.phase, "done": mission.done,
        "path": [list(p) for p in path], "samples": samples if keep_samples else [],
        "live": [e for e in estimates if e.get("mark") == "live"],
        "filter_counts": dict(filt.counts), "link": dict(link.counters), "mission": mission.summary(),
        "channel_model": channel_name(channel), "channel": channel.gaussian_equivalent(), "channel_draw": {k: float(v) for k, v in vars(channel.draw).items()},
        "channel_map": getattr(channel, "map_path", None),   # a field channel: the map this flight flew
        "bound_model": bound_model(channel),
        "targets_sent": [list(t) for t in link.sent_targets],
        "sim_s": link.t, "wall_s": time.perf_counter() - wall0,
    }


def bound_model(channel) -> dict:
    """The Gaussian part of this flight's channel, for the Cramér-Rao bound (the channel's ``bound_model()``:
    see ``AfarChannel.bound_model`` and ``sim.channels.ChannelModel.bound_model``)."""
    return channel.bound_model()


_PUBLISHED = ("status", "estimate", "map", "target")  # the mission's outputs the IQ-level flowgraph publishes


def _deliver(new, mission, store, keep, publish=None):
    for s in new:
        mission.on_sample(s)
        if keep:
            store.append(s)
        if publish is not None:
            publish("sample", s)
