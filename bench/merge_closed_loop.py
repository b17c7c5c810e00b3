"""Merge several ``afar_bench closed-loop`` result files (a campaign run in chunks of seeds) into one report.

    .venv/bin/python bench/merge_closed_loop.py out/bench/s3/cl_5000_*.json -o out/bench/closed_loop_5000.json \\
        [--md out/bench/closed_loop_5000.md] [--extra PAPER_LAWNMOWER.json]

On a shared machine a 100-mission campaign is run as chunks (``--seed0 5000 --missions 10``, ...), each
writing its JSON whole when done, so that a campaign cut short still reports the chunks finished. The rows are
concatenated (a seed/strategy found twice is kept once), and the summary, the bound, the targets and the
Markdown recomputed with afar_bench's own functions. ``--extra``: rows of other strategies from another run on
the same seeds (the paper and lawnmower presets, which do not depend on the default's planner).
"""
import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

from afar_blocks.apps.bench import _targets, _write_json, bound_summary, closed_markdown, summarize  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("files", nargs="+")
    ap.add_argument("-o", "--out", required=True)
    ap.add_argument("--md")
    ap.add_argument("--extra", action="append", default=[])
    args = ap.parse_args(argv)
    parts = [json.loads(Path(f).read_text()) for f in args.files]
    extra = [json.loads(Path(f).read_text()) for f in args.extra]
    marks = parts[0]["marks_s"]
    seen, rows = set(), []
    for p in parts + extra:
        for r in p["results"]:
            k = (r["mission"], r["strategy"], r["mark_s"])
            if k not in seen:
                seen.add(k)
                rows.append(r)
    seeds = sorted({r["mission"] for p in parts for r in p["results"]})
    rows = [r for r in rows if r["mission"] in seeds]
    strategies = sorted({r["strategy"] for r in rows})
    summary = summarize([r for r in rows if r["error_m"] is not None], "strategy", marks)
    bound = bound_summary(rows, marks)
    wall = sum(p["wall_s"] for p in parts)
    task_cpu = sum(r["cpu_s"] for r in rows if r.get("cpu_s") is not None and r["mark_s"] == marks[0])
    out = {"kind": "closed-loop", "missions": len(seeds), "seeds": seeds, "strategies": strategies,
           "channel": parts[0].get("channel"), "marks_s": marks, "results": rows, "summary": summary,
           "bound_default": bound, "targets": _targets(summary, bound, marks, wall, len(seeds)), "wall_s": wall,
           "jobs": parts[0]["jobs"], "cpus": parts[0]["cpus"], "merged_from": [str(f) for f in args.files + args.extra],
           "throughput": {"tasks": len(rows) // len(marks), "wall_s": wall,
                          "tasks_per_s": len(rows) / len(marks) / max(wall, 1e-9), "task_cpu_s": task_cpu,
                          "tasks_per_cpu_s": len(rows) / len(marks) / max(task_cpu, 1e-9)}}
    _write_json(args.out, out)
    md = closed_markdown(out)
    if args.md:
        Path(args.md).write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
