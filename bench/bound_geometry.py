#!/usr/bin/env python3
"""How well any path inside the drone box can locate a rover outside it: the Cramér-Rao bound by distance north
of the drone box, for paths a planner could fly (issue 12's "no miss > 100 m" against the physics).

    .venv/bin/python bench/bound_geometry.py [--md out/bench/bound_geometry.md]

The rover box reaches ~110 m north of the drone box (core/field.py): about 4 rovers in 10 lie outside it, and
the drone can come no nearer than the box's edge (less the 5-m margin). For a rover at the box's east-west
centre, D metres north of the edge, the bound (core/bound.py: unknown P0 and exponent, or the exponent known) is
computed on the calibrated channel's Gaussian part (sim/afar_channel.json: exponent, clear shadowing std and
correlation distance, fast fading, the antenna's overhead null; blockage, censoring and saturation left out, so
it is a lower bound) for 600-s paths at 5 m/s, one sample per second of 30 readings:

- lawnmower: north-south legs 30 m apart over the whole box, at 40 m (the search altitude) or 100 m;
- north strip: legs 20 m apart over the box's northern 60 m, at 40 m;
- north edge: back and forth along the edge, at 20, 40 or 100 m;
- two altitudes: the lawnmower's legs alternately at 40 and 100 m. The twin's clear shadowing is a field over
  the horizontal position (sim/channel.py), so a revisit at another altitude sees the same shadowing and the
  altitude pair cancels it: this row holds only as far as the world's shadowing does not change with the
  drone's altitude, which the four shared flights (each flown at one altitude) cannot tell.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

from afar_blocks.core.bound import model_kwargs, position_crlb  # noqa: E402
from afar_blocks.core.field import AFAR_FIELD  # noqa: E402
from afar_blocks.sim.channel import bound_model  # noqa: E402

SPEED, MARKS, READINGS = 5.0, (180, 600), 30.0


def _walk(waypoints, alts, duration_s: int):
    """Points one second apart along the waypoints (repeated), each leg at its altitude: (e, n, h)."""
    wp = np.asarray(waypoints, float)
    pts = []
    while len(pts) < duration_s:
        for (a, b), h in zip(zip(wp[:-1], wp[1:]), alts):
            k = max(int(np.hypot(*(b - a)) / SPEED), 1)
            f = np.arange(k)[:, None] / k
            pts += [(*p, h) for p in a + (b - a) * f]
    p = np.array(pts[:duration_s])
    return p[:, 0], p[:, 1], p[:, 2]


def _legs(e0, e1, n0, n1, spacing):
    wps = []
    for i, e in enumerate(np.arange(e0, e1 + 1e-9, spacing)):
        wps += [(e, n0), (e, n1)] if i % 2 == 0 else [(e, n1), (e, n0)]
    return wps


def paths(field=AFAR_FIELD, duration_s: int = 600):
    f = field.frame
    box = field.drone_box
    e1, n1 = (float(v) for v in f.to_en(box.lat_max, box.lon_max))
    m = field.margin_m
    E0, E1, N0, N1 = m, e1 - m, m, n1 - m
    lawn = _legs(E0, E1, N0, N1, 30.0)
    strip = _legs(E0, E1, N1 - 60.0, N1, 20.0)
    edge = [(E0, N1), (E1, N1)] * 20
    out = {
        "lawnmower, 40 m": _walk(lawn, [40.0] * len(lawn), duration_s),
        "lawnmower, 100 m": _walk(lawn, [100.0] * len(lawn), duration_s),
        "north strip, 40 m": _walk(strip * 4, [40.0] * (4 * len(strip)), duration_s),
        "north edge, 20 m": _walk(edge, [20.0] * len(edge), duration_s),
        "north edge, 40 m": _walk(edge, [40.0] * len(edge), duration_s),
        "north edge, 100 m": _walk(edge, [100.0] * len(edge), duration_s),
        "lawnmower, legs at 40 / 100 m": _walk(lawn * 2, [40.0, 100.0] * len(lawn), duration_s),
    }
    return out, (E0 + E1) / 2.0, N1 + m


def table(distances=(-100.0, 0.0, 10.0, 30.0, 60.0, 100.0)):
    kw = model_kwargs(bound_model())
    ps, ce, edge_n = paths()
    rows = []
    for name, (e, n, h) in ps.items():
        cells = []
        for d in distances:
            tx = (ce, edge_n + d)
            for mark in MARKS:
                sl = slice(0, mark)
                b = [position_crlb(e[sl], n[sl], h[sl], *tx, counts=np.full(mark, READINGS), known_exponent=known,
                                   **kw) for known in (False, True)]
                cells.append(b)
        rows.append((name, cells))
    return rows, distances


def markdown(rows, distances) -> list[str]:
    def name(d):
        return "centre of the box" if d < 0 else f"{d:g} m north of the edge"
    lines = ["| rover | " + " | ".join(p for p, _ in rows) + " |", "| --- |" + " --- |" * len(rows)]
    for k, d in enumerate(distances):
        cells = [cells[k * len(MARKS):(k + 1) * len(MARKS)] for _, cells in rows]
        lines.append(f"| {name(d)} | " + " | ".join(" / ".join(f"{b[0]:.0f}" for b in c) + f" ({c[-1][1]:.0f})"
                                                    for c in cells) + " |")
    lines += ["", "RMS position bound in metres at " + " / ".join(f"{m} s" for m in MARKS) + ", P0 and the exponent "
              f"unknown (in brackets: at {MARKS[-1]} s with the exponent known)."]
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--md", help="also write the table here")
    args = ap.parse_args(argv)
    lines = markdown(*table())
    print("\n".join(lines))
    if args.md:
        Path(args.md).parent.mkdir(parents=True, exist_ok=True)
        Path(args.md).write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
