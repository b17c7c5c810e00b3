#!/usr/bin/env python3
"""The per-channel closed-loop table (README, "On every shipped channel model") from campaigns run per strategy:
``afar_bench closed-loop --channel NAME --strategies default`` and ``--strategies paper,lawnmower``, written as
DIR/def_NAME.json and DIR/pl_NAME.json; the table is over the missions (seeds) both runs flew. Prints the Markdown rows and the paper / default
ratio of the means at each mark (issue 13's target: >= 3x at both marks).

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
    rows, ratios = [], []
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
    print("| channel | missions | strategy | mean @ 180 s | median @ 180 s | mean @ 600 s | median @ 600 s |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    print("\n".join(rows))
    print()
    print("| channel | missions | paper / default, mean @ 180 s | @ 600 s | >= 3x at both marks |")
    print("| --- | --- | --- | --- | --- |")
    print("\n".join(ratios))
    return 0


if __name__ == "__main__":
    sys.exit(main())
