"""Write the example maps of the ``field`` channel: python/afar_blocks/sim/channels/field_example*.npz.

    .venv/bin/python bench/make_field_example.py              # the shipped set: draws 0..9
    .venv/bin/python bench/make_field_example.py --seed 3 -o PATH   # one map

The ``two-ray`` model's Ec/N0 (its mean link budget: 14.2 dB at 100 m, free space, ground reflection on eps_r
15, the fitted antenna pattern) at 40 m altitude, level attitude, plus a frozen draw of its 5.2 dB / 28 m
shadowing field, on a 5 m grid over +-500 m around the rover (axes relative to the rover). A stand-in for a
ray tracer's or a measured map, in the format a user would bring.

The shipped example is a SET of ten such maps, one shadowing draw each (seeds 0..9: ``field_example.npz`` is
draw 0, ``field_example_<k>.npz`` draw k), and a campaign's mission flies the map its seed selects (seed mod
10). The axes are relative, so one map puts the same shadowing around every rover: a campaign on one map
measures that one draw a hundred times over (on draws 0, 1 and 2 the default's ratio to the paper preset at
3 minutes was 2.65x, 2.14x and 3.97x over the same 40 missions), not the model.

Each node holds the mean power over its 5 x 5 m cell (``--sub`` x ``--sub`` points, averaged in linear
power), not the value at the node: within ~80 m of the rover the direct and reflected rays beat with a period
under the grid step (7.7e-4 d^2 m at 3.24 GHz, 40 m over a 1.5 m antenna: 1.9 m at 50 m out), so point samples
alias that lobing into a false 5..8-dB structure that no receiver averaging over a second of flight sees.
A measured map or a ray tracer's area average holds the cell mean too.

``--seed K -o PATH`` writes the one map of draw K, ``--alt 20,40,70,100`` a map with a layer per altitude; fly
one with ``--channel field --channel-params '{"path": "PATH"}'`` (a list of paths or a glob: a set).
"""
import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))
from afar_blocks.sim.channels import make_channel  # noqa: E402
from afar_blocks.sim.channels.field import EXAMPLE_SET, cell_mean_map  # noqa: E402

ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--seed", type=int, default=None, help="the one shadowing draw to write (default: the set)")
ap.add_argument("-o", "--out", default=None, help="where (default: the shipped files)")
ap.add_argument("--sub", type=int, default=20, help="points per cell side for the cell mean (1: point samples)")
ap.add_argument("--alt", default="40", help="the map's altitude (m), or several, comma-separated: one layer each")
args = ap.parse_args()
ax = np.arange(-500.0, 500.0 + 1e-9, 5.0)
alts = [float(a) for a in args.alt.split(",")]
alt = alts if len(alts) > 1 else alts[0]          # several: a layer each; one: a one-layer map


if args.seed is not None:
    if not args.out and not 0 <= args.seed < len(EXAMPLE_SET):
        ap.error(f"--seed {args.seed} is not one of the shipped draws 0..{len(EXAMPLE_SET) - 1}: give -o")
    jobs = [(args.seed, Path(args.out) if args.out else Path(EXAMPLE_SET[args.seed]))]
else:
    if args.out:
        ap.error("-o writes one map: give --seed too")
    jobs = list(enumerate(map(Path, EXAMPLE_SET)))
for seed, out in jobs:
    ch = make_channel("two-ray", (0.0, 0.0), seed=seed, params={"link_ref_db_std": 0.0})
    v = cell_mean_map(ch, ax, ax, alt, sub=args.sub)
    np.savez_compressed(out, east_m=ax, north_m=ax, ecn0_db=v.astype(np.float32), relative=np.array(True),
                        alt_m=np.array(alt))
    print(f"wrote {out}: draw {seed}, {v.shape}, Ec/N0 {v.min():.1f}..{v.max():.1f} dB", flush=True)
