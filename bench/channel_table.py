#!/usr/bin/env python3
"""The per-channel closed-loop table (README, "On every shipped channel model") from campaigns run per strategy:
``afar_bench closed-loop --channel NAME --strategies default`` and ``--strategies paper,lawnmower``, written as
DIR/def_NAME.json and DIR/pl_NAME.json; the table is over the missions (seeds) both runs flew. Prints the Markdown rows and the paper / default
ratio of the means at each mark (issue 13's target: >= 3x at both marks), and, for a campaign on a set of
``field`` maps (the example's ten shadowing draws), the same ratio map by map.

  .venv/bin/python bench/channel_table.py out/bench/channels
"""
import json
import sys
from pathlib import Path

import numpy as np

CHANNELS = ("afar", "free-space-clipping", "two-ray", "field")


def _summary(rows, key):
    """mean and median of ``key`` per mark ("180", "600") over the rows."""
    out = {}
    for m in sorted({r["mark_s"] for r in rows}):
        v = np.array([r[key] for r in rows if r["mark_s"] == m and r[key] is not None], float)
        out[f"{m:g}"] = {"mean": float(np.mean(v)), "median": float(np.median(v)), "n": int(v.size)}
    return out


def main(argv=None):
    d = Path((argv or sys.argv[1:] or ["out/bench/channels"])[0])
    rows, ratios, by_map = [], [], []
    for ch in CHANNELS:
        parts = [json.loads(p.read_text()) for p in (d / f"def_{ch}.json", d / f"pl_{ch}.json") if p.exists()]
        if not parts:
            continue
        common = sorted(set.intersection(*(set(p["seeds"]) for p in parts)))   # the missions flown by every run
        seeds = [common]
        summ, bound = {}, None
        for p in parts:
            for st in p["strategies"]:
                summ[st] = _summary([r for r in p["results"] if r["strategy"] == st and r["mission"] in common],
                                    "error_m")
                if st == "default":
                    bound = _summary([r for r in p["results"] if r["strategy"] == st and r["mission"] in common],
                                     "crlb_m")
        n = len(seeds[0])
        have = [s for s in ("default", "paper", "lawnmower") if s in summ]

        def cell(key, mark):
            return " / ".join(f"{summ[s][mark][key]:.1f}" for s in have)
        rows.append(f"| {ch} | {n} | {' / '.join(have)} | {cell('mean', '180')} | {cell('median', '180')} | "
                    f"{cell('mean', '600')} | {cell('median', '600')} |")
        if bound:
            rows.append(f"| {ch} | {n} | Cramér-Rao bound (default's paths) | {bound['180']['mean']:.1f} | "
                        f"{bound['180']['median']:.1f} | {bound['600']['mean']:.1f} | {bound['600']['median']:.1f} |")
        if "default" in summ and "paper" in summ:
            r = [summ["paper"][m]["mean"] / summ["default"][m]["mean"] for m in ("180", "600")]
            ratios.append(f"| {ch} | {n} | {r[0]:.2f}x | {r[1]:.2f}x | {'met' if min(r) >= 3 else 'not met'} |")
            by_map += _map_rows(ch, [r for p in parts for r in p["results"] if r["mission"] in common])
    print("| channel | missions | strategy | mean @ 180 s | median @ 180 s | mean @ 600 s | median @ 600 s |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    print("\n".join(rows))
    print()
    print("| channel | missions | paper / default, mean @ 180 s | @ 600 s | >= 3x at both marks |")
    print("| --- | --- | --- | --- | --- |")
    print("\n".join(ratios))
    if by_map:
        print()
        print("| channel | map | missions | default mean @ 180 / 600 s | paper | paper / default @ 180 / 600 s |")
        print("| --- | --- | --- | --- | --- | --- |")
        print("\n".join(by_map))
    return 0


def _map_rows(ch, results):
    """The paper / default ratio per map, for a campaign that flew a set of field maps (rows with
    ``channel_map``; nothing for one map or another model)."""
    maps = sorted({r.get("channel_map") for r in results if r.get("channel_map")})
    if len(maps) < 2:
        return []
    out = []
    for mp in maps:
        part = [r for r in results if r.get("channel_map") == mp and r["error_m"] is not None]
        mean = {(st, m): np.mean([r["error_m"] for r in part if r["strategy"] == st and r["mark_s"] == m])
                for st in ("default", "paper") for m in (180.0, 600.0)}
        n = len({r["mission"] for r in part})
        out.append(f"| {ch} | {Path(mp).name} | {n} | {mean['default', 180.0]:.1f} / {mean['default', 600.0]:.1f} | "
                   f"{mean['paper', 180.0]:.1f} / {mean['paper', 600.0]:.1f} | "
                   f"{mean['paper', 180.0] / mean['default', 180.0]:.2f}x / "
                   f"{mean['paper', 600.0] / mean['default', 600.0]:.2f}x |")
    return out


if __name__ == "__main__":
    sys.exit(main())
