"""afar_monitor: the operator's live view of a mission (beside QGroundControl), from its ZMQ publisher.

    afar_monitor                                  # window: map, drone, path, samples, posterior, estimate
    afar_monitor --print                          # one line per message
    afar_monitor --png out/live.png --every 5     # headless: a snapshot every 5 s
    afar_monitor --record stream.jsonl            # keep the stream (JSON lines) as well
    afar_monitor --replay stream.jsonl --png f.png   # draw a recorded stream (its last frame, or --until T)

The picture (apps/plots.py's style, shared with the PNGs written at the marks): axes in metres east/north of
the launch point, both boxes, the power map's mean and the samples coloured by power on one colour bar, the
pilot-lost samples, the posterior's 50 % and 90 % credible regions (default preset), the latest estimate with
its sigma_m circle and the estimates given at the marks, the drone now (position, heading arrow) with its path
and its next target, the truth when the publisher is a simulation; beside it a panel with the mission time,
phase, the drone's position, altitude, heading and speed, the MAVLink link, GPS and pilot status and the marks.
Both levels of afar_sim (``--iq`` and ``--readings``) and afar_rx_usrp publish the same topics.

Ctrl-C, SIGTERM and SIGHUP stop it cleanly (exit 0): the last snapshot written (--png), the socket closed.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

from ..core.field import AFAR_FIELD
from ..core.geodesy import distance_m
from ..core.publisher import JsonSubscriber
from .common import EXIT_STATUS, StopFlag, stopped_line

PATH_MAX = 50000  # telemetry points kept for the path (10 Hz: over an hour)


def _line(topic, msg) -> str:
    if topic == "estimate":
        return (f"[estimate {msg.get('mark')}] t={_num(msg.get('t_mission')):7.1f}s "
                f"lat={_num(msg.get('lat')):.6f} lon={_num(msg.get('lon')):.6f} sigma={_num(msg.get('sigma_m')):.1f} m")
    if topic == "map":
        return f"[map] t={msg.get('t_mission')} {len(msg.get('mu') or [])} rows"
    return f"[{topic}] " + json.dumps(msg, separators=(",", ":"))[:200]


def _num(v, default=math.nan) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else default


def _mark_name(m):
    from ..core.mission import mark_name
    return mark_name(m)


class MonitorState:
    """What the stream has said so far, kept small: the last telemetry and the path, the samples, the
    estimates (live and marks), the last map, the phase and mission clock, the link, the truth. No drawing."""

    def __init__(self):
        self.tel = None
        self.tel_wall = None
        self.path = []
        self.samples = []
        self.live = None
        self.marks = {}
        self.marks_s = None
        self.map = None
        self.target = None
        self.phase = None
        self.t0 = None         # takeoff on the mission clock (t - t_mission)
        self.t_last = None     # latest time stamp seen (mission clock)
        self.link = None       # True / False / None (not known yet)
        self.link_detail = ""
        self.truth = None
        self.counts = {}
        self.last_wall = None
        self.errors = 0

    def add(self, topic, msg, t_wall=None):
        """One message (a dict) of ``topic``; ``t_wall``: when it arrived (time.time(); default now)."""
        if not isinstance(msg, dict):
            self.errors += 1
            return
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self.last_wall = time.time() if t_wall is None else float(t_wall)
        t = _num(msg.get("t"))
        if math.isfinite(t):
            self.t_last = t if self.t_last is None else max(self.t_last, t)
        tm = _num(msg.get("t_mission"))
        if math.isfinite(t) and math.isfinite(tm) and topic == "status":
            self.t0 = t - tm
        if topic == "telemetry":
            if math.isfinite(_num(msg.get("lat"))) and math.isfinite(_num(msg.get("lon"))):
                self.tel = msg
                self.tel_wall = self.last_wall
                self.path.append((msg["lat"], msg["lon"]))
                if len(self.path) > PATH_MAX:
                    del self.path[: len(self.path) - PATH_MAX]
        elif topic == "sample":
            if math.isfinite(_num(msg.get("lat"))) and math.isfinite(_num(msg.get("lon"))):
                self.samples.append({k: msg.get(k) for k in ("lat", "lon", "power_db", "kind", "accepted", "reason",
                                                             "t_end")})
        elif topic == "estimate":
            if math.isfinite(_num(msg.get("lat"))) and math.isfinite(_num(msg.get("lon"))):
                if msg.get("mark") in (None, "live"):
                    self.live = msg
                else:
                    self.marks[msg["mark"]] = msg
                    if self.live is None or _num(msg.get("t_mission"), -1) >= _num(self.live.get("t_mission"), -1):
                        self.live = msg
        elif topic == "map":
            self.map = msg
        elif topic == "target":
            self.target = msg
        elif topic == "status":
            self._status(msg)

    def _status(self, msg):
        ev = msg.get("event")
        if msg.get("phase"):
            self.phase = msg["phase"]
        if isinstance(msg.get("marks_s"), list):
            self.marks_s = [float(v) for v in msg["marks_s"] if isinstance(v, (int, float))]
        if ev == "truth" and math.isfinite(_num(msg.get("lat"))) and math.isfinite(_num(msg.get("lon"))):
            self.truth = (float(msg["lat"]), float(msg["lon"]))
        elif ev == "link" and "up" in msg:  # the bridge's
            self.link, self.link_detail = bool(msg["up"]), str(msg.get("detail", ""))
        elif ev in ("link_up", "link_down"):  # the mission's
            self.link, self.link_detail = ev == "link_up", str(msg.get("detail", ""))

    # what the panel shows
    def t_mission(self):
        if self.t0 is None or self.t_last is None:
            return None
        return self.t_last - self.t0

    def pilot(self) -> str:
        if not self.samples:
            return "no sample yet"
        s = self.samples[-1]
        kind = s.get("kind") or ("measured" if s.get("accepted") else "rejected")
        p = _num(s.get("power_db"))
        return {"measured": f"locked ({p:.1f} dB)", "saturated": f"SATURATED ({p:.1f} dB)",
                "censored": "LOST (weaker than the floor)"}.get(kind, f"{kind}: {str(s.get('reason', ''))[:28]}")


class LiveView:
    """The picture of a :class:`MonitorState`: the map axes (``ax``) with its colour bar (``cax``), a zoom
    around the estimate (``zax``: the credible regions and the drone's circles are a few tens of metres across
    late in a flight), the status panel (``pax``) and the legend under the map. ``draw`` redraws all from
    the state; ``save`` writes a PNG."""

    def __init__(self, field=AFAR_FIELD, interactive=True):
        import matplotlib
        if not interactive:
            matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from mpl_toolkits.axes_grid1 import make_axes_locatable

        from .plots import launch_frame
        self.plt = plt
        self.field = field
        self.frame = launch_frame(field)
        self.fig = plt.figure(figsize=(14.0, 8.4))
        self.ax = self.fig.add_axes([0.055, 0.2, 0.55, 0.72])
        self.cax = make_axes_locatable(self.ax).append_axes("right", size="3%", pad=0.08)
        self.zax = self.fig.add_axes([0.705, 0.53, 0.27, 0.39])
        self.pax = self.fig.add_axes([0.67, 0.01, 0.33, 0.44])
        if interactive:
            plt.ion()
            plt.show(block=False)

    def _map_layers(self, st):
        """(mu grid E, N, mu) of the last map message in the view's frame, or None; (E, N, level) of its credible
        region, or None."""
        import numpy as np

        from ..core.credible import credible_grid
        from ..core.geodesy import EnuFrame
        fr, mu, cred = self.frame, None, None
        if st.map and st.map.get("mu"):
            try:
                z = np.asarray(st.map["mu"], float)
                b = st.map["box"]
                LO, LA = np.meshgrid(np.linspace(b["lon_min"], b["lon_max"], z.shape[1]),
                                     np.linspace(b["lat_min"], b["lat_max"], z.shape[0]))
                ME, MN = fr.to_en(LA, LO)
                mu = (ME, MN, z)
            except (KeyError, TypeError, ValueError, IndexError):
                st.errors += 1
        if st.map and st.map.get("credible"):
            try:
                origin, ce, cn, lev = credible_grid(st.map["credible"])
                CE, CN = np.meshgrid(ce, cn)
                la, lo = EnuFrame(*origin).to_latlon(CE, CN)
                PE, PN = fr.to_en(la, lo)
                cred = (PE, PN, lev)
            except ValueError:
                st.errors += 1
        return mu, cred

    def _scene(self, ax, st, mu, cred, norm, zoom=False):
        """Everything on the map, on ``ax`` (the main map, or the zoom)."""
        import numpy as np
        from matplotlib.patches import FancyArrow

        from . import plots
        fr, field = self.frame, self.field
        if mu is not None:
            ax.pcolormesh(*mu, shading="auto", cmap=plots.POWER_CMAP, norm=norm, alpha=0.75, zorder=1)
        if cred is not None:
            plots.draw_credible(ax, *cred, labels=not zoom)
        if st.path:
            p = np.array(st.path)
            plots.draw_track(ax, fr, p[:, 0], p[:, 1])
        plots.draw_boxes(ax, field, fr)
        sc = plots.draw_samples(ax, fr, st.samples, norm, size=40 if zoom else 16)
        for name, e in sorted(st.marks.items(), key=lambda kv: _num(kv[1].get("t_mission"), 0)):
            if e is not st.live:
                plots.draw_estimate(ax, fr, e, label=None, color="0.15", ms=9, circle=False)
                ee, en = fr.to_en(e["lat"], e["lon"])
                ax.annotate(name, (float(ee), float(en)), xytext=(6, -10), textcoords="offset points", fontsize=8,
                            clip_on=True)
        if st.live is not None:
            lab = "estimate" + (f" ({st.live.get('mark')})" if st.live.get("mark") not in (None, "live") else "")
            plots.draw_estimate(ax, fr, st.live, label=lab)
        plots.draw_truth(ax, fr, st.truth)
        if st.target is not None and math.isfinite(_num(st.target.get("lat"))):
            te, tn = fr.to_en(st.target["lat"], st.target["lon"])
            ax.plot([float(te)], [float(tn)], marker="x", color="#0b8f3c", ms=10, mew=2, ls="none", zorder=6,
                    label="next target")
        if st.tel is not None:
            de, dn = (float(v) for v in fr.to_en(st.tel["lat"], st.tel["lon"]))
            ax.plot([de], [dn], marker="o", color="#00b7ff", mec="k", mew=1.2, ms=11, ls="none", zorder=9,
                    label="drone", gid="drone")
            hdg = _num(st.tel.get("heading_deg"))
            if math.isfinite(hdg):
                L = 10.0 if zoom else 28.0
                ax.add_patch(FancyArrow(de, dn, L * math.sin(math.radians(hdg)), L * math.cos(math.radians(hdg)),
                                        width=L / 14, head_width=L / 3, head_length=L / 3, length_includes_head=True,
                                        color="#00b7ff", ec="k", lw=0.8, zorder=9, gid="heading"))
        return sc

    def draw(self, st: MonitorState):
        import numpy as np
        from matplotlib.cm import ScalarMappable

        from . import plots
        ax, zax, fr = self.ax, self.zax, self.frame
        for a in (ax, self.cax, zax, self.pax):
            a.clear()
        for lg in list(self.fig.legends):
            lg.remove()
        mu, cred = self._map_layers(st)
        sp = np.array([_num(s.get("power_db")) for s in st.samples if s.get("kind") in (None, "measured",
                                                                                         "saturated")])
        norm = plots.power_norm(None if mu is None else mu[2], sp)
        plots.setup_axes(ax, self.field, fr)
        sc = self._scene(ax, st, mu, cred, norm)
        self.fig.colorbar(sc if sc is not None else ScalarMappable(norm=norm, cmap=plots.POWER_CMAP), cax=self.cax,
                          label="power (dB): samples" + (" and map mean" if mu is not None else ""))
        # the zoom: around the estimate (else the drone), wide enough for the 90 % region and sigma_m
        centre = st.live if st.live is not None else st.tel
        half = plots.zoom_half_m(None if st.live is None else st.live.get("sigma_m"))
        if centre is not None:
            ce, cn = (float(v) for v in fr.to_en(centre["lat"], centre["lon"]))
            self._scene(zax, st, mu, cred, norm, zoom=True)
            zax.set_xlim(ce - half, ce + half)
            zax.set_ylim(cn - half, cn + half)
            zax.set_title(f"zoom: {2 * half:.0f} m around the " + ("estimate" if st.live is not None else "drone"),
                          fontsize=9)
        else:
            zax.set_title("zoom: no estimate yet", fontsize=9)
        zax.set_aspect("equal")
        zax.tick_params(labelsize=7)
        zax.ticklabel_format(useOffset=False, style="plain")
        zax.grid(True, color="0.85", lw=0.5)
        tm = st.t_mission()
        phase = st.phase or "-"
        self.fig.suptitle(f"gr-afar live   mission time {'-' if tm is None else f'{tm:.1f} s'}   phase "
                          f"{phase.upper()}", fontsize=13, fontweight="bold")
        self._panel(st)
        h, lab = ax.get_legend_handles_labels()
        self.fig.legend(h, lab, loc="lower left", bbox_to_anchor=(0.03, 0.0), ncol=5, fontsize=8.5, frameon=False)
        self.fig.canvas.draw_idle()

    def _panel(self, st: MonitorState):
        pax = self.pax
        pax.set_axis_off()
        tel = st.tel or {}
        lines = []
        tm = st.t_mission()
        lines.append(("MISSION", f"{'-' if tm is None else f'{tm:7.1f} s'}   phase {st.phase or '-'}"))
        if st.tel is not None:
            e, n = (float(v) for v in self.frame.to_en(tel["lat"], tel["lon"]))
            sp = math.hypot(_num(tel.get("vn_mps"), 0.0), _num(tel.get("ve_mps"), 0.0))
            lines += [("DRONE", f"{tel['lat']:.6f}, {tel['lon']:.6f}"),
                      ("", f"E {e:.0f} m, N {n:.0f} m of launch"),
                      ("", f"alt {_num(tel.get('alt_m')):5.1f} m   hdg {_num(tel.get('heading_deg')):5.0f} deg"),
                      ("", f"speed {sp:4.1f} m/s   {tel.get('mode', '?')}"
                           f" {'armed' if tel.get('armed') else 'disarmed'}"),
                      ("GPS", ("3D fix" if tel.get("gps_ok", True) else "NO FIX") +
                       (f" ({tel['satellites']} sats)" if isinstance(tel.get("satellites"), int) else ""))]
        else:
            lines.append(("DRONE", "no telemetry yet"))
        quiet = (st.last_wall - st.tel_wall) if st.tel_wall is not None and st.last_wall is not None else None
        link = {True: "up", False: "DOWN", None: "up (telemetry)" if st.tel is not None else "-"}[st.link]
        if quiet is not None and quiet > 3.0:
            link += f", no telemetry for {quiet:.0f} s"
        lines.append(("LINK", link + (f": {st.link_detail[:26]}" if st.link is False and st.link_detail else "")))
        lines.append(("PILOT", st.pilot()))
        kinds = {}
        for s in st.samples:
            k = s.get("kind") or ("measured" if s.get("accepted") else "rejected")
            kinds[k] = kinds.get(k, 0) + 1
        names = {"censored": "lost", "measured": "meas.", "rejected": "rej.", "saturated": "sat."}
        lines.append(("SAMPLES", f"{len(st.samples)}: " + ", ".join(f"{v} {names.get(k, k)}"
                                                                    for k, v in sorted(kinds.items()))
                      if st.samples else "0"))
        e = st.live
        if e is not None:
            lines.append(("ESTIMATE", f"{e['lat']:.6f}, {e['lon']:.6f}"))
            extra = ""
            if st.truth is not None:
                extra = f"  error {float(distance_m(st.truth[0], st.truth[1], e['lat'], e['lon'])):.1f} m"
            lines.append(("", f"sigma {_num(e.get('sigma_m')):.1f} m at {_num(e.get('t_mission')):.0f} s{extra}"))
        else:
            lines.append(("ESTIMATE", "-"))
        marks = dict((_mark_name(m), m) for m in (st.marks_s or []))
        for name in st.marks:
            marks.setdefault(name, st.marks[name].get("mark_s"))
        if not marks:
            lines.append(("MARKS", "-"))
        for i, (name, ms) in enumerate(sorted(marks.items(), key=lambda kv: _num(kv[1], math.inf))):
            m = st.marks.get(name)
            if m is not None:
                err = ""
                if st.truth is not None:
                    err = f" err {float(distance_m(st.truth[0], st.truth[1], m['lat'], m['lon'])):.0f} m"
                txt = f"{name:<5s} given, sigma {_num(m.get('sigma_m')):.0f} m{err}"
            elif tm is not None and ms is not None:
                txt = f"{name:<5s} due in {max(0.0, ms - tm):5.0f} s"
            else:
                txt = f"{name:<5s} due"
            lines.append(("MARKS" if i == 0 else "", txt))
        if st.truth is not None:
            lines.append(("TRUTH", f"{st.truth[0]:.6f}, {st.truth[1]:.6f} (twin)"))
        dy = 1.0 / (len(lines) + 0.35 * sum(1 for h, _ in lines if h) + 0.3)
        y = 1.0
        for head, text in lines:
            if head:
                y -= 0.35 * dy
            alarm = "DOWN" in text or "LOST" in text or "NO FIX" in text or "SATURATED" in text
            pax.text(0.0, y, head, fontsize=9, fontweight="bold", family="monospace", va="top",
                     color="#b00020" if alarm else "k", transform=pax.transAxes)
            pax.text(0.24, y, text, fontsize=9, family="monospace", va="top", transform=pax.transAxes,
                     color="#b00020" if alarm else "k")
            y -= dy

    def save(self, st, path):
        self.draw(st)
        tmp = f"{path}.tmp.png"
        self.fig.savefig(tmp, dpi=100)
        os.replace(tmp, path)  # a viewer never sees half a file

    def close(self):
        self.plt.close(self.fig)


def read_stream(path):
    """The (topic, msg, t_wall) of a stream recorded with --record (JSON lines); malformed lines raise
    ValueError naming the line."""
    out = []
    with open(path, encoding="utf-8") as f:
        for i, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                r = json.loads(line)
                out.append((str(r["topic"]), r["msg"], float(r.get("t_wall", 0.0))))
            except (ValueError, KeyError, TypeError) as exc:
                raise ValueError(f"{path}:{i}: not a recorded message ({exc!r})") from None
    return out


def _replay(args) -> int:
    try:
        stream = read_stream(args.replay)
    except (OSError, ValueError) as exc:  # no such file, or not a recorded stream
        print(f"afar_monitor: {exc}", file=sys.stderr)
        return 2
    st = MonitorState()
    for topic, msg, tw in stream:
        if args.until is not None and st.t_mission() is not None and st.t_mission() > args.until:
            break
        if args.print_only:
            print(_line(topic, msg))
        st.add(topic, msg, tw)
    if args.print_only:
        return 0
    if not args.png:
        print("afar_monitor: --replay draws into --png FILE", file=sys.stderr)
        return 2
    view = LiveView(interactive=False)
    view.save(st, args.png)
    view.close()
    print(f"afar_monitor: {len(stream)} messages from {args.replay}; wrote {args.png}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="afar_monitor", description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1] + "\n" + EXIT_STATUS)
    ap.add_argument("--connect", default="tcp://127.0.0.1:5556", help="the publisher's endpoint")
    ap.add_argument("--topics", default="", help="comma-separated topics (default: all)")
    ap.add_argument("--print", dest="print_only", action="store_true", help="print messages, draw nothing")
    ap.add_argument("--png", help="headless: write snapshots to this PNG file")
    ap.add_argument("--every", type=float, default=2.0, help="seconds between redraws/snapshots")
    ap.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: until Ctrl-C)")
    ap.add_argument("--count", type=int, default=0, help="stop after this many messages (0: no limit)")
    ap.add_argument("--record", metavar="FILE", help="append every message received to FILE (JSON lines)")
    ap.add_argument("--replay", metavar="FILE", help="draw a stream recorded with --record (no socket)")
    ap.add_argument("--until", type=float, default=None, metavar="T",
                    help="with --replay: stop at this mission time (s)")
    args = ap.parse_args(argv)
    if args.replay:
        return _replay(args)
    if not args.print_only and not args.png and not args.record and not os.environ.get("DISPLAY"):
        print("afar_monitor: no display; use --print, --png FILE or --record FILE", file=sys.stderr)
        return 2
    with StopFlag(prog="afar_monitor") as stop:
        rc = _watch(args, stop)
        if stop:
            print(stopped_line("afar_monitor", stop), file=sys.stderr)
        return rc


def _watch(args, stop) -> int:
    topics = [t for t in args.topics.split(",") if t] or [""]
    rec = None
    if args.record:
        from ..core.jsonlog import JsonLinesWriter
        rec = JsonLinesWriter(args.record)
    st = MonitorState()
    view = None
    if not args.print_only and not (args.record and not args.png and not os.environ.get("DISPLAY")):
        view = LiveView(interactive=not args.png)
    sub = JsonSubscriber(args.connect, topics)
    t0 = time.monotonic()
    last_draw = 0.0
    n = 0
    try:
        while not stop:
            if args.duration and time.monotonic() - t0 > args.duration:
                break
            try:
                got = sub.recv(timeout_s=0.2)
            except ValueError as exc:
                print(f"afar_monitor: {exc}", file=sys.stderr)
                continue
            if got is not None:
                n += 1
                topic, msg = got
                tw = time.time()
                if rec is not None:
                    rec.write({"t_wall": tw, "topic": topic, "msg": msg})
                if args.print_only:
                    print(_line(topic, msg), flush=True)
                st.add(topic, msg, tw)
            if view is not None and time.monotonic() - last_draw > args.every:
                last_draw = time.monotonic()
                if args.png:
                    view.save(st, args.png)
                else:
                    view.draw(st)
                    view.plt.pause(0.01)
            if args.count and n >= args.count:
                break
    finally:
        if view is not None and args.png:
            view.save(st, args.png)
        sub.close()
        if rec is not None:
            rec.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
