"""A class's load on two trees side by side: another tree (``--before``) against this one.

    python scripts/measure_before_after.py --before /path/to/other/.venv/bin/python
        [--label-before a6862fb] [--pairs 3] [--clients 30] [--dragging 10] [--seconds 30]
        [--watchers 20] [--json docs/capacity_frame_cost.json]

Runs ``tissue load --mode private`` (``python -m tissue_app.cli load``) with each tree's own
interpreter, alternating before, after, after, before, ... (``--pairs`` of each), 15 s apart,
then the same with ``--watchers`` tabs that only watch (two of each). The machine is shared and
noisy: the summary is each side's median of every figure and the ratio after / before. Writes
the runs (each with its ``variant``) and the summary to the JSON file and prints the table
docs/classroom.md quotes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tissue_tools.capacity import ROLE_TABLE_HEAD, role_row

#: the figures the summary compares: name -> the value of a run's report
FIGURES = {
    "dragging_updates_per_s_median": lambda r: (r["updates_per_s_by_role"]["dragging"] or {}).get("median"),
    "p95_frame_ms_worst_session": lambda r: r["session_frame_ms"]["p95_max"],
    "p95_frame_ms_median_session": lambda r: statistics.median(r["session_frame_ms"]["p95"]),
    "p95_frame_ms_worst_fast_session": lambda r: _p95(r, fast=True, worst=True),
    "p95_frame_ms_median_fast_session": lambda r: _p95(r, fast=True, worst=False),
    "p95_frame_ms_worst_slow_session": lambda r: _p95(r, fast=False, worst=True),
    "server_cpu_pct_one_core": lambda r: r["server_cpu_pct_one_core"],
    "cpu_ms_per_session_frame": lambda r: r["cpu_ms_per_session_frame"],
    # a session frame's CPU in the process that computes it: the main process (which also runs
    # the front) and worker 1 (its sessions only)
    "main_cpu_ms_per_session_frame": lambda r: _process(r, "main"),
    "worker_cpu_ms_per_session_frame": lambda r: _process(r, "w1-"),
}


def _process(r: dict, key: str) -> float | None:
    """A process's CPU ms per session frame (None: a report without it)."""
    return ((r.get("by_process") or {}).get(key) or {}).get("cpu_ms_per_session_frame")


#: a session computing more frames/s than this is a dragging tab's (dragging or relaxing); the
#: watching tabs' sessions compute 1-4 while their pages play the beat
FAST_FPS = 10.0


def _p95(r: dict, fast: bool, worst: bool) -> float | None:
    """The worst / median p95 frame time of the sessions computing more (``fast``) or fewer
    frames/s than :data:`FAST_FPS` (either tree's report has each session's fps)."""
    v = [p for p, f in zip(r["session_frame_ms"]["p95"], r["session_fps"], strict=True)
         if (f > FAST_FPS) == fast]
    return (max(v) if worst else statistics.median(v)) if v else None


def _load(python: str, clients: int, dragging: int, seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "load.json"
        cmd = [python, "-m", "tissue_app.cli", "load", "--mode", "private", "--clients", str(clients),
               "--dragging", str(dragging), "--seconds", f"{seconds:g}", "--json", str(out)]
        subprocess.run(cmd, check=False, capture_output=True, timeout=seconds + 300)
        return json.loads(out.read_text(encoding="utf-8"))


def _summary(runs: list[dict], sides: tuple[str, str]) -> dict:
    out = {}
    for name, get in FIGURES.items():
        med = {}
        for side in sides:
            values = [v for r in runs if r["variant"] == side and (v := get(r)) is not None]
            med[side] = round(statistics.median(values), 3) if values else None
        before, after = med[sides[0]], med[sides[1]]
        out[name] = {"before": before, "after": after,
                     "after_over_before": round(after / before, 3) if before and after is not None else None}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", required=True, help="the other tree's python (its venv)")
    ap.add_argument("--label-before", default="before")
    ap.add_argument("--label-after", default="after")
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--clients", type=int, default=30)
    ap.add_argument("--dragging", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--watchers", type=int, default=20, help="tabs of the watching-only runs (0: none)")
    ap.add_argument("--pause", type=float, default=15.0, help="seconds between runs")
    ap.add_argument("--json", default="docs/capacity_frame_cost.json")
    ap.add_argument("--summary-only", action="store_true",
                    help="recompute the summary of the JSON file's runs, run nothing")
    args = ap.parse_args()
    if args.summary_only:
        out = json.loads(Path(args.json).read_text(encoding="utf-8"))
        _finish(out, args)
        return 0
    pythons = {args.label_before: args.before, args.label_after: sys.executable}
    sides = (args.label_before, args.label_after)
    order = [sides[((i + 1) // 2) % 2] for i in range(2 * args.pairs)]  # B A A B B A ...
    out: dict = {"command": " ".join(["scripts/measure_before_after.py", *sys.argv[1:]]),
                 "order": order, "runs": [], "watching": []}
    plans = [("runs", args.clients, args.dragging, order)]
    if args.watchers:
        plans.append(("watching", args.watchers, 0, order[:4]))
    for key, clients, dragging, sequence in plans:
        for side in sequence:
            r = _load(pythons[side], clients, dragging, args.seconds)
            r["variant"] = f"{side}, {clients} tabs, {dragging} dragging"
            r["side"] = side
            out[key].append(r)
            print(role_row(r, r["variant"]), flush=True)
            time.sleep(args.pause)
    _finish(out, args)
    return 0


def _finish(out: dict, args) -> None:
    """Summarise ``out``'s runs, write the JSON file and print the table and the summary."""
    sides = (args.label_before, args.label_after)
    for key in ("runs", "watching"):
        runs = [dict(r, variant=r["side"]) for r in out[key]]
        if runs:
            out[f"summary_{key}"] = _summary(runs, sides)
    Path(args.json).write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    print(ROLE_TABLE_HEAD)
    for r in out["runs"] + out["watching"]:
        print(role_row(r, r["variant"]))
    print(json.dumps({k: v for k, v in out.items() if k.startswith("summary")}, indent=1))


if __name__ == "__main__":
    raise SystemExit(main())
