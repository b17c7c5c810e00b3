"""afar_monitor: subscribe to a mission's ZMQ publisher and draw the live map and path, or print.

    afar_monitor                                  # window with the map, path, samples, estimate
    afar_monitor --print                          # one line per message
    afar_monitor --png out/live.png --every 5     # headless: a snapshot every 5 s

Ctrl-C, SIGTERM and SIGHUP stop it cleanly (exit 0): the last snapshot written (--png), the socket closed.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

from ..core.field import AFAR_FIELD
from ..core.publisher import JsonSubscriber
from .common import EXIT_STATUS, StopFlag, stopped_line


def _line(topic, msg) -> str:
    if topic == "estimate":
        return (f"[estimate {msg.get('mark')}] t={msg.get('t_mission', float('nan')):7.1f}s "
                f"lat={msg.get('lat'):.6f} lon={msg.get('lon'):.6f} sigma={msg.get('sigma_m', float('nan')):.1f} m")
    if topic == "map":
        return f"[map] t={msg.get('t_mission')} {len(msg.get('mu') or [])} rows"
    return f"[{topic}] " + json.dumps(msg, separators=(",", ":"))[:200]


class LiveMap:
    """The picture: boxes, last map snapshot, path, samples coloured by power, estimates."""

    def __init__(self, field=AFAR_FIELD, interactive=True):
        import matplotlib
        if not interactive:
            matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        self.plt = plt
        self.field = field
        self.path = []
        self.samples = []
        self.estimates = []
        self.map = None
        self.fig, self.ax = plt.subplots(figsize=(7, 7))
        if interactive:
            plt.ion()
            plt.show(block=False)

    def add(self, topic, msg):
        if topic == "telemetry" and msg.get("lat") is not None:
            self.path.append((msg["lon"], msg["lat"]))
        elif topic == "sample" and msg.get("lat") is not None:
            self.samples.append((msg["lon"], msg["lat"], msg.get("power_db"), bool(msg.get("accepted"))))
        elif topic == "estimate":
            self.estimates.append(msg)
        elif topic == "map":
            self.map = msg

    def draw(self):
        ax = self.ax
        ax.clear()
        if self.map and self.map.get("mu"):
            b = self.map["box"]
            ax.imshow(self.map["mu"], origin="lower", extent=(b["lon_min"], b["lon_max"], b["lat_min"], b["lat_max"]),
                      aspect="auto", alpha=0.7, cmap="viridis")
        for name, box, style in (("drone box", self.field.drone_box, "w-"), ("rover box", self.field.rover_box, "m--")):
            ring = box.polygon()
            ax.plot([p[1] for p in ring], [p[0] for p in ring], style, lw=1.5, label=name)
        if self.path:
            xs, ys = zip(*self.path)
            ax.plot(xs, ys, "-", color="orange", lw=1, label="path")
        acc = [s for s in self.samples if s[3] and s[2] is not None]
        if acc:
            xs, ys, ps, _ = zip(*acc)
            ax.scatter(xs, ys, c=ps, s=12, cmap="inferno", label="samples")
        if self.estimates:
            e = self.estimates[-1]
            ax.plot(e["lon"], e["lat"], "r*", ms=16, label=f"estimate ({e.get('mark')})")
        ax.set_xlabel("longitude")
        ax.set_ylabel("latitude")
        ax.legend(loc="lower left", fontsize=8)
        ax.set_title(f"gr-afar live: {len(self.samples)} samples")
        self.fig.canvas.draw_idle()

    def save(self, path):
        self.draw()
        self.fig.savefig(path, dpi=100)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="afar_monitor", description=__doc__.split("\n")[0], epilog=EXIT_STATUS)
    ap.add_argument("--connect", default="tcp://127.0.0.1:5556", help="the publisher's endpoint")
    ap.add_argument("--topics", default="", help="comma-separated topics (default: all)")
    ap.add_argument("--print", dest="print_only", action="store_true", help="print messages, draw nothing")
    ap.add_argument("--png", help="headless: write snapshots to this PNG file")
    ap.add_argument("--every", type=float, default=2.0, help="seconds between redraws/snapshots")
    ap.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: until Ctrl-C)")
    ap.add_argument("--count", type=int, default=0, help="stop after this many messages (0: no limit)")
    args = ap.parse_args(argv)
    if not args.print_only and not args.png and not os.environ.get("DISPLAY"):
        print("afar_monitor: no display; use --print or --png FILE", file=sys.stderr)
        return 2
    with StopFlag(prog="afar_monitor") as stop:
        rc = _watch(args, stop)
        if stop:
            print(stopped_line("afar_monitor", stop), file=sys.stderr)
        return rc


def _watch(args, stop) -> int:
    topics = [t for t in args.topics.split(",") if t] or [""]
    live = LiveMap(interactive=not args.png) if not args.print_only else None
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
                if args.print_only:
                    print(_line(topic, msg), flush=True)
                else:
                    live.add(topic, msg)
            if live is not None and time.monotonic() - last_draw > args.every:
                last_draw = time.monotonic()
                if args.png:
                    live.save(args.png)
                else:
                    live.draw()
                    live.plt.pause(0.01)
            if args.count and n >= args.count:
                break
    finally:
        if live is not None and args.png:
            live.save(args.png)
        sub.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
