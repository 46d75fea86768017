"""The beat played in the page against every frame streamed, side by side in one tree.

    python scripts/measure_page_beat.py [--clients 30] [--dragging 10] [--seconds 30]
                                        [--sweep 30,36,45] [--json docs/capacity_page_beat.json]

Runs ``tissue load --mode private`` (``tissue_tools.capacity.run_private``) in the order
page, streamed, streamed, page: the tabs acknowledging the beat as a browser's page does and
playing it while their tissue is at rest, then the same tabs streamed every frame
(``--stream-all``, what a client without the page's evaluator gets), 15 s apart; then, with
the page beat, a sweep of client counts with a third of them dragging. Writes the runs (each
with its ``variant``) to the JSON file and prints the table docs/classroom.md quotes.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from tissue_tools.capacity import ROLE_TABLE_HEAD, role_row, run_private

PAGE, STREAMED = "the page plays the beat at rest", "every frame streamed (--stream-all)"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=30)
    ap.add_argument("--dragging", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--sweep", default="30,36,45", help="client counts (a third dragging); '' for none")
    ap.add_argument("--pause", type=float, default=15.0, help="seconds between runs")
    ap.add_argument("--json", default="docs/capacity_page_beat.json")
    ap.add_argument("--keep-runs", action="store_true",
                    help="keep the side-by-side runs of the JSON file, run the sweep only")
    args = ap.parse_args()
    runs = []
    if args.keep_runs:
        with open(args.json, encoding="utf-8") as f:
            runs = json.load(f)["runs"]
    for variant in () if args.keep_runs else (PAGE, STREAMED, STREAMED, PAGE):
        r = run_private(args.clients, args.seconds, dragging=args.dragging,
                        page_beat=variant == PAGE)
        r["variant"] = variant
        runs.append(r)
        print(role_row(r, variant), flush=True)
        time.sleep(args.pause)
    sweep = []
    for n in [int(x) for x in args.sweep.split(",") if x]:
        r = run_private(n, args.seconds, dragging=n // 3, page_beat=True)
        r["variant"] = f"{PAGE}, {n} tabs"
        sweep.append(r)
        print(role_row(r, r["variant"]), flush=True)
        time.sleep(args.pause)
    held = [r["clients"] for r in sweep if r["passed"]]
    out = {
        "command": (f"scripts/measure_page_beat.py --clients {args.clients} --dragging "
                    f"{args.dragging} --seconds {args.seconds:g} --sweep {args.sweep}: "
                    "tissue load --mode private (--workers auto), the page beat and "
                    "--stream-all alternating (page, streamed, streamed, page), then a sweep "
                    "with a third of the tabs dragging"),
        "machine": f"{os.cpu_count()} cores, the load generator on the same machine",
        "runs": runs, "sweep": sweep, "largest_held": max(held, default=None),
    }
    with open(args.json, "w", encoding="utf-8") as f:
        json.dump(out, f, indent=1)
    print(ROLE_TABLE_HEAD)
    for r in runs + sweep:
        print(role_row(r, r["variant"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
