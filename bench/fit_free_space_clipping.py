"""Fit the ``free-space-clipping`` channel on AERPAW's emulator flight, and say how well it fits.

    .venv/bin/python bench/fit_free_space_clipping.py [--data DIR] [--no-write]

The record (``2023-11-09-emulator.csv``, truth from ``emulator-flight.json``): power_db of every reading in
flight against the 3-D distance to the rover's antenna. The model: power = T(link_db - 10 n log10 d) +
offset, where T is the twin's own sounder (``twin_readings.sounder_readings``: the calibrated receiver's noise
and I/Q clipper, the median power_db for a pilot at that Ec/N0, offset 0). Fitted by robust least squares
(soft L1, so the few drop-out readings do not pull it): the offset puts the twin's clipping plateau at the
record's ceiling (its 99.9th percentile), then link_db with n = 2 (free space), and once with n free (grid
1.5..3) to show where the record's slope lies. The reading spread is the robust std (1.4826 MAD) of the
residuals beyond 80 m (past the clipper's knee). Then the twin with the fitted channel flown along the record's own path (ReadingTwin) against the
record, per distance bin. Writes ``python/afar_blocks/sim/channels/free_space_clipping.json`` and
``out/bench/fit_free_space_clipping.json``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))

from afar_blocks.apps.bench import _write_json  # noqa: E402
from afar_blocks.core import flightlog  # noqa: E402
from afar_blocks.core.field import AFAR_FIELD  # noqa: E402
from afar_blocks.core.paths import testbed_dir  # noqa: E402
from afar_blocks.sim.channel import load_params  # noqa: E402
from afar_blocks.sim.channels import make_channel  # noqa: E402
from afar_blocks.sim.channels.free_space import PARAMS_PATH  # noqa: E402
from afar_blocks.sim.twin_readings import ReadingTwin, sounder_readings  # noqa: E402

BINS = np.array([30, 45, 60, 80, 100, 130, 160, 200, 240])


def twin_curve(rx: dict):
    """Median power_db (offset 0) of the twin's sounder against Ec/N0, on a 0.25 dB grid."""
    g = np.arange(-10.0, 70.0, 0.25)
    rng = np.random.default_rng(0)
    r = sounder_readings(np.repeat(g, 64), float(rx["noise_dbfs"]), rng, clip=float(rx["clip"]))
    return g, np.median(r["power_db"].reshape(g.size, 64), axis=1)


def main(argv=None) -> int:
    from scipy.optimize import least_squares
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=None)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    data = Path(args.data) if args.data else testbed_dir()
    rec = flightlog.read_flight(data / "2023-11-09-emulator.csv")
    f = AFAR_FIELD.frame
    e, n = f.to_en(rec.lat, rec.lon)
    te, tn = (float(v) for v in f.to_en(*rec.truth))
    h_r = 1.5
    fly = (rec.t_s > rec.takeoff_s) & (rec.alt_m > 5.0)
    d = np.sqrt((e - te) ** 2 + (n - tn) ** 2 + (rec.alt_m - h_r) ** 2)[fly]
    p = rec.power_db[fly]
    rx = load_params()["receiver"]
    g, curve = twin_curve(rx)

    def model(x, n_exp):
        link, off = x[0], x[1]
        return np.interp(link - 10 * n_exp * np.log10(d), g, curve) + off

    # the clipping level: the record's ceiling (its 99.9th percentile: 5 % of the readings in flight sit within
    # 0.15 dB of it) is the twin's plateau, which sets the offset; then the link by robust least squares
    ceiling = float(np.percentile(p, 99.9))
    off = ceiling - float(curve[-1])
    fit2 = least_squares(lambda x: model([x[0], off], 2.0) - p, x0=[70.0], loss="soft_l1", f_scale=1.0)
    link = float(fit2.x[0])
    # the exponent left free (grid, the link refitted at each): where the record's slope lies
    grid = np.arange(1.5, 3.01, 0.01)
    cost = []
    for ne in grid:
        fx = least_squares(lambda x: model([x[0], off], ne) - p, x0=[link], loss="soft_l1", f_scale=1.0)
        cost.append((fx.cost, ne, float(fx.x[0])))
    best = min(cost)
    fitn = type("F", (), {"x": [best[2], off, best[1]]})
    res = p - model([link, off], 2.0)
    far = d >= 80.0  # beyond the clipper's knee: the reading-to-reading spread of a free-space link
    mad = 1.4826 * np.median(np.abs(res[far] - np.median(res[far])))
    out = {"flight": rec.name, "readings": int(p.size), "link_db": link, "power_offset_db": off,
           "free_fit": {"link_db": float(fitn.x[0]), "power_offset_db": float(fitn.x[1]), "exponent": float(fitn.x[2])},
           "residual_rms_db": float(np.sqrt(np.mean(res ** 2))), "residual_robust_std_db_beyond_80m": float(mad),
           "residual_median_db": float(np.median(res)), "share_within_2db": float(np.mean(np.abs(res) < 2.0)),
           "record_ceiling_db": float(np.percentile(p, 99.9))}
    print(f"emulator flight {rec.name}: {p.size} readings in flight, {d.min():.0f}..{d.max():.0f} m from the rover")
    print(f"fit (n = 2): link_db {link:.2f} dB at 1 m, power offset {off:+.2f} dB (plateau {curve[-1] + off:.2f} dB; "
          f"record ceiling {out['record_ceiling_db']:.2f} dB)")
    print(f"fit (n free): n = {fitn.x[2]:.3f}, link_db {fitn.x[0]:.2f}, offset {fitn.x[1]:+.2f}")
    print(f"residuals: rms {out['residual_rms_db']:.2f} dB, robust std beyond 80 m {mad:.2f} dB, median {np.median(res):+.2f} dB, "
          f"{100 * out['share_within_2db']:.1f} % within 2 dB")
    params = {"source": f"bench/fit_free_space_clipping.py on {rec.name}", "link_db": round(link, 3), "exponent": 2.0,
              "rover_height_m": h_r,
              "receiver": {"power_offset_db_mean": round(off, 3), "power_offset_db_std": 0.0,
                           "interference": {"duty": 0.0}},
              "fast_fading": {"std_db": round(float(mad), 3), "hover_std_db": round(float(mad), 3)}}
    if not args.no_write:
        PARAMS_PATH.write_text(json.dumps(params, indent=1) + "\n")
        print(f"wrote {PARAMS_PATH}")
    # the twin with these parameters flown along the record's own path, against the record
    ch = make_channel("free-space-clipping", (te, tn), seed=0, params=params)
    tw = ReadingTwin(ch)
    r = tw.readings(rec.t_s[fly], e[fly], n[fly], rec.alt_m[fly], rec.heading_deg[fly])
    rows = []
    print("\n| distance (m) | readings | record median power_db | twin median | record std | twin std |")
    print("| --- | --- | --- | --- | --- | --- |")
    for a, b in zip(BINS[:-1], BINS[1:]):
        s = (d >= a) & (d < b)
        if s.sum() < 20:
            continue
        row = {"from_m": float(a), "to_m": float(b), "n": int(s.sum()), "record_median": float(np.median(p[s])),
               "twin_median": float(np.median(r["power_db"][s])), "record_std": float(np.std(p[s])),
               "twin_std": float(np.std(r["power_db"][s]))}
        rows.append(row)
        print(f"| {a:.0f}..{b:.0f} | {row['n']} | {row['record_median']:.2f} | {row['twin_median']:.2f} | "
              f"{row['record_std']:.2f} | {row['twin_std']:.2f} |")
    tw_res = r["power_db"] - p
    out["twin_along_path"] = {"bins": rows, "median_diff_db": float(np.median(tw_res)),
                              "rms_diff_db": float(np.sqrt(np.mean(tw_res ** 2))),
                              "quality_median": {"record": float(np.median(rec.quality_db[fly])),
                                                 "twin": float(np.median(r["quality_db"]))}}
    print(f"\ntwin - record along the path: median {np.median(tw_res):+.2f} dB, rms {out['twin_along_path']['rms_diff_db']:.2f} dB;"
          f" quality median record {out['twin_along_path']['quality_median']['record']:.1f} / twin "
          f"{out['twin_along_path']['quality_median']['twin']:.1f} dB")
    _write_json(ROOT / "out" / "bench" / "fit_free_space_clipping.json", out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
