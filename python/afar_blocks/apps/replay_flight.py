"""afar_replay --flight: a real flight record replayed offline through the sample filter and the radio map.

    afar_replay --flight FLIGHT.csv -o ESTIMATES.json [--preset paper|default|both] [--marks 180,600]
                [--takeoff-s T] [--truth LAT,LON] [--plots DIR] [--baselines] [--config CONFIG.json] [-q]

The record's readings and positions are fed, in time order, to the preset's sample filter and radio map (the
paper preset takes its samples where the drone hovered, found from the record's ground speed; the default
samples the whole path), and the estimate is taken at each mark (seconds after takeoff) from the samples that
ended by then. Truth and takeoff time come from the ``*-flights.json`` beside the record, or from the options.
The JSON holds ``estimates``: a list of {preset, mark_s, lat, lon, sigma_m, error_m (when the truth is known),
...}; ``--baselines`` adds the strongest sample ("max") and the log-distance ML fit with exponent 2 ("mle").
``--plots DIR`` writes one radio-map PNG per preset and mark (mu and sigma on both boxes, path, samples,
estimate, truth; for the default preset also the transmitter posterior).

``--config`` is a JSON file ``{"default": {"map": {...}, "filter": {...}}, "paper": {...}}`` of overrides.

Ctrl-C, SIGTERM and SIGHUP stop the replay at once (exit 0; no flowgraph here): the estimates JSON is written
only when the replay is whole.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

PROG = "afar_replay"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"{PROG} --flight", description="Replay a flight record offline through the "
                                "sample filter and the radio map; estimates at the marks.")
    p.add_argument("--flight", required=True, metavar="FLIGHT.csv", help="flight record (afar-testbed CSV format)")
    p.add_argument("-o", "--out", metavar="ESTIMATES.json", help="write the estimates here (JSON)")
    p.add_argument("--preset", choices=("paper", "default", "both"), default="both")
    p.add_argument("--marks", default="180,600", help="seconds after takeoff, comma-separated (default 180,600)")
    p.add_argument("--takeoff-s", type=float, default=None, help="takeoff time in the record's t_s (overrides "
                   "the JSON beside it; default: first reading above 1 m)")
    p.add_argument("--truth", default=None, metavar="LAT,LON", help="true transmitter position (overrides the JSON)")
    p.add_argument("--plots", default=None, metavar="DIR", help="write radio-map PNGs here")
    p.add_argument("--baselines", action="store_true", help="also the strongest sample and the exponent-2 ML fit")
    p.add_argument("--config", default=None, metavar="CONFIG.json", help="per-preset overrides (see above)")
    p.add_argument("-q", "--quiet", action="store_true", help="no table on stdout")
    return p


def _parse_truth(text):
    try:
        lat, lon = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--truth must be LAT,LON in degrees, got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise ValueError(f"--truth {text!r} is not a latitude,longitude")
    return lat, lon


def _parse_marks(text):
    try:
        marks = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--marks must be numbers separated by commas, got {text!r}") from None
    if not marks or any(not math.isfinite(m) or m < 0 for m in marks):
        raise ValueError(f"--marks must be non-negative seconds, got {text!r}")
    return marks


def _load_config(path):
    if path is None:
        return {}
    try:
        cfg = json.loads(Path(path).read_text())
    except OSError as exc:
        raise ValueError(f"--config {path}: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"--config {path}: not valid JSON ({exc})") from None
    if not isinstance(cfg, dict) or any(k not in ("paper", "default") or not isinstance(v, dict) for k, v in cfg.items()):
        raise ValueError(f"--config {path}: must be an object with 'paper' and/or 'default' sections")
    for name, sec in cfg.items():
        bad = sorted(set(sec) - {"map", "filter"})
        if bad:
            raise ValueError(f"--config {path}: section {name!r} has unknown key(s) {bad} (map, filter)")
    return cfg


def plot_mark(path, preset, mark, radio_map, samples, est, truth, field):
    """One PNG: power map mu and sigma over both boxes with the path, samples, estimate and truth (and for the
    default preset the transmitter posterior). The drawing is shared with afar_sim (apps/plots.py)."""
    from .plots import map_layers, plot_map
    plot_map(path, f"{preset}, {mark:.0f} s", field, map_layers(radio_map), samples, est, truth)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    from .common import StopFlag, stopped_line
    args = build_parser().parse_args(argv)
    stop = StopFlag(prog=PROG).install()
    try:
        with stop.interrupting():  # pure numpy/sklearn work: a signal ends it at once
            return _run(args)
    except KeyboardInterrupt:
        print(stopped_line(PROG, stop), file=sys.stderr)
        return 0
    except ValueError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    finally:
        stop.restore()


def _run(args) -> int:
    from ..core import flightlog
    from ..core.field import AFAR_FIELD
    from ..core.offline import replay_record

    truth = _parse_truth(args.truth) if args.truth else None
    marks = _parse_marks(args.marks)
    cfg = _load_config(args.config)
    rec = flightlog.read_flight(args.flight, takeoff_s=args.takeoff_s, truth=truth)
    presets = ("paper", "default") if args.preset == "both" else (args.preset,)
    plots = None
    if args.plots:
        plots = Path(args.plots)
        plots.mkdir(parents=True, exist_ok=True)

    written = []

    def on_mark(preset, mark, m, samples):
        if plots is None:
            return
        est = m.estimate()
        path = plots / f"{rec.name}-{preset}-{mark:.0f}s.png"
        plot_mark(path, preset, mark, m, samples, est, rec.truth, AFAR_FIELD)
        written.append(str(path))

    t0 = time.time()
    rows = replay_record(rec, presets, marks, baselines=args.baselines, on_mark=on_mark,
                         map_overrides={k: v.get("map") for k, v in cfg.items()},
                         filter_overrides={k: v.get("filter") for k, v in cfg.items()})
    elapsed = time.time() - t0
    end = float(rec.t_mission[-1])
    out = {"flight": rec.name, "record": str(rec.path), "takeoff_s": float(rec.takeoff_s),
           "truth": None if rec.truth is None else {"lat": rec.truth[0], "lon": rec.truth[1]},
           "record_end_mission_s": end, "marks_s": marks, "seconds": elapsed,
           "estimates": [{k: v for k, v in r.items() if k != "filter_counts"} for r in rows], "plots": written}
    for r in out["estimates"]:
        if r["mark_s"] > end:
            r["note"] = f"the record ends {end:.0f} s after takeoff: estimate from all of it"
    if args.out:
        p = Path(args.out)
        if p.parent and not p.parent.exists():
            p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(out, indent=1, default=float) + "\n")
    if not args.quiet:
        print(f"{rec.name}: takeoff at {rec.takeoff_s:.1f} s, "
              + ("truth unknown" if rec.truth is None else f"truth {rec.truth[0]:.6f}, {rec.truth[1]:.6f}")
              + f" ({elapsed:.1f} s)")
        print(f"{'preset':8s} {'mark_s':>6s} {'lat':>11s} {'lon':>12s} {'sigma_m':>8s} {'error_m':>8s}")
        for r in out["estimates"]:
            err = "" if r["error_m"] is None else f"{r['error_m']:8.1f}"
            sig = "" if r["sigma_m"] is None else f"{r['sigma_m']:8.1f}"
            print(f"{r['preset']:8s} {r['mark_s']:6.0f} {r['lat']:11.6f} {r['lon']:12.6f} {sig:>8s} {err:>8s}")
        for w in written:
            print("wrote", w)
        if args.out:
            print("wrote", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
