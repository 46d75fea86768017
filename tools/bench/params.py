"""``tissue bench`` part ``params``: what a parameter change costs the running simulation.

Two measurements on a :class:`tissue_app.runtime.loop.SimulationLoop` stepping the built-in heart
scene at 60 frames/s in its own thread, with a drag held on the lattice centre (so the physics
runs every frame, as while a user pulls the tissue):

``patch`` rows: the time from posting a structural-stiffness change (a command that calls
``Simulation.update_params`` in the simulation thread, as ``PATCH /api/params`` and the GUI
do) to the first frame published after it, median and max over ``rounds`` changes (ms). It
includes the wait for the next frame tick (up to one 16.7 ms period). ``variant``:
``field`` patches ``{"physics": {"structural": {"k": v}}}`` (the REST API's partial patch);
``full`` patches the whole of ``sim.params()`` with that one value changed (what the GUI
sent per slider tick before parameter changes became typed diffs). ``accuracy``: ``manual``
(the step as set) or ``balanced`` (the automatic step choice; ``pilot_reruns`` counts the
changes after which the step went back to the provisional setting, i.e. the 0.3-5 s pilot
ran again).

``slider`` rows: the frame time (ms, ``SimulationLoop.stats`` style: command time plus
the frame, median and 95th percentile) and the achieved frame rate while k changes 30 times
per second for ``seconds`` seconds (a slider drag through the GUI's keyed post: latest
wins), beside the same window without changes (``variant`` ``none``).

Runs on older trees too (only ``Simulation.update_params`` / ``params`` and the session's
``post``), so ``python -m tissue_tools.bench.params`` measures a checkout's "before".

Side by side (:func:`side_by_side`): ``python -m tissue_tools.bench.params --before
OTHER_PYTHON [N ...]`` runs this file in fresh processes under the other checkout's
interpreter and under this one, alternating (``--alternations``, default 2), and reports
per row the median over the runs of each side and the ratio before / after. The "before"
rows are what that tree's clients sent (``full`` patches from the GUI), the "after" rows
what this one's send (``field`` from both the GUI and the REST API).
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
import tempfile
import threading
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

__all__ = ["PARAMS_SIZES", "bench_params", "markdown_table", "side_by_side", "summarize"]

#: physics lattice sides measured (16: the heart's own)
PARAMS_SIZES = (16, 64)
#: slider ticks per second of the drag measurement
SLIDER_HZ = 30.0


def _session(N: int, accuracy: str):
    from tissue.scene import resolve_scene
    from tissue.simulation import Simulation
    try:
        from tissue_app.runtime.loop import SimulationLoop
    except ImportError:  # a checkout from before the app's rooms
        from tissue_app.session import SimulationSession as SimulationLoop

    scene = resolve_scene("heart").model_copy(deep=True)
    scene.physics.lattice = (N, N)
    scene.physics.accuracy = accuracy
    scene.playback.playing = False
    sim = Simulation(scene)
    sim.wait_for_step_choice(120.0)
    centre = sim.model.rest[sim.model.n // 2 + N // 2]
    sim.begin_drag("bench", centre)
    sim.move_drag("bench", centre + np.array([0.0, 0.0, 1.0]))
    session = SimulationLoop(sim, fps=60.0, name="bench-params")
    frames: list[tuple[float, float]] = []  # (publish time, frame_ms)
    lock = threading.Lock()

    def listener(info) -> None:
        with lock:
            frames.append((time.perf_counter(), float(info.frame_ms)))

    session.add_listener(listener)
    session.start()
    return session, frames, lock


def _patch(variant: str, k: float, sim) -> dict:
    if variant == "field":
        return {"physics": {"structural": {"k": k}}}
    full = copy.deepcopy(sim.params())
    full.pop("step", None)
    full["physics"]["structural"]["k"] = k
    return full


def _wait_settled(session, seconds: float) -> None:
    """Let the kernel's thread choice and (balanced) the step choice settle."""
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        src = session.call(lambda s: s.step_setting.source)
        if src != "provisional":
            break
        time.sleep(0.05)
    time.sleep(max(0.0, t_end - time.perf_counter()) if seconds < 1.5 else 1.0)


def _patch_rows(N, accuracy, variant, rounds, log) -> dict:
    session, frames, lock = _session(N, accuracy)
    try:
        _wait_settled(session, 1.5)
        times, reruns = [], 0
        for r in range(rounds):
            k = 40.0 + (r % 2) * 5.0 + 1.0
            applied = {}
            done = threading.Event()

            def cmd(sim, k=k, applied=applied, done=done):
                sim.update_params(_patch(variant, k, sim))
                applied["t"] = time.perf_counter()
                applied["source"] = sim.step_setting.source
                done.set()

            t0 = time.perf_counter()
            session.post(cmd)
            done.wait(60.0)
            t_first = None
            deadline = time.perf_counter() + 60.0
            while t_first is None and time.perf_counter() < deadline:
                with lock:
                    later = [t for t, _ in frames if t > applied.get("t", float("inf"))]
                if later:
                    t_first = later[0]
                else:
                    time.sleep(0.001)
            times.append(((t_first or float("nan")) - t0) * 1e3)
            reruns += applied.get("source") == "provisional"
            # the next change after the loop has settled (the pilot, if one started, finished)
            _wait_settled(session, 0.3)
        row = {"n": N, "accuracy": accuracy, "variant": variant, "rounds": rounds,
               "median_ms": float(np.median(times)), "max_ms": float(np.max(times)),
               "pilot_reruns": int(reruns)}
        log(f"params patch N={N} {accuracy} {variant}: {row['median_ms']:.1f} ms median, "
            f"{row['max_ms']:.1f} max to the first frame; pilot reruns {reruns}/{rounds}")
        return row
    finally:
        session.stop()


def _slider_rows(N, seconds, log) -> list[dict]:
    session, frames, lock = _session(N, "manual")
    rows = []
    try:
        _wait_settled(session, 1.5)
        for variant in ("none", "field", "full"):
            with lock:
                start = len(frames)
            t0 = time.perf_counter()
            ticks = 0
            while time.perf_counter() - t0 < seconds:
                if variant != "none":
                    k = 30.0 + 20.0 * (ticks % 30) / 30.0

                    def cmd(sim, k=k, variant=variant):
                        sim.update_params(_patch(variant, k, sim))

                    session.post(cmd, key=("param", "physics", "structural", "k"))
                ticks += 1
                time.sleep(max(0.0, t0 + ticks / SLIDER_HZ - time.perf_counter()))
            elapsed = time.perf_counter() - t0
            with lock:
                ms = [m for _, m in frames[start:]]
            row = {"n": N, "variant": variant, "seconds": elapsed, "ticks": ticks if variant != "none" else 0,
                   "frames": len(ms), "fps": len(ms) / elapsed,
                   "frame_ms_median": float(np.median(ms)) if ms else None,  # no frame published
                   "frame_ms_p95": float(np.percentile(ms, 95)) if ms else None}
            rows.append(row)
            log(f"params slider N={N} {variant}: frame {row['frame_ms_median']} ms median, "
                f"{row['frame_ms_p95']} p95, {row['fps']:.0f} fps")
            time.sleep(0.5)
    finally:
        session.stop()
    return rows


def bench_params(sizes=PARAMS_SIZES, rounds: int = 7, seconds: float = 3.0, log=print) -> dict:
    """``{"patch": [rows], "slider": [rows]}`` (see the module doc)."""
    patch, slider = [], []
    for N in sizes:
        for accuracy in ("manual", "balanced"):
            for variant in ("field", "full"):
                patch.append(_patch_rows(N, accuracy, variant, rounds, log))
        slider.extend(_slider_rows(N, seconds, log))
    return {"patch": patch, "slider": slider}


def _run_side(python: str, sizes, rounds: int, seconds: float) -> dict:
    """One fresh process running this file's :func:`bench_params` under ``python`` (its own
    tree's ``tissue``: the file is run by path, outside both trees, adding nothing to sys.path)."""
    code = ("import runpy, sys; sys.argv = sys.argv[1:]; "
            "runpy.run_path(sys.argv[0], run_name='__main__')")
    args = [python, "-c", code, os.path.abspath(__file__), "--rounds", str(rounds),
            "--seconds", str(seconds), *map(str, sizes)]
    with tempfile.TemporaryDirectory() as cwd:
        out = subprocess.run(args, cwd=cwd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


#: (metric, the before side's variant, the after side's): what each tree's clients send
_PAIRS = (("patch", "full", "field"), ("patch", "field", "field"), ("slider", "full", "field"),
          ("slider", "none", "none"))


def side_by_side(before_python: str, sizes=PARAMS_SIZES, alternations: int = 2, rounds: int = 7,
                 seconds: float = 3.0, log=print) -> dict:
    """Before (``before_python``'s tree) and after (this interpreter's), ``alternations``
    fresh runs each, interleaved; ``rows``: per measurement the median over each side's runs
    and ``ratio`` = before / after (see the module doc)."""
    runs: dict[str, list[dict]] = {"before": [], "after": []}
    for i in range(alternations):
        for side, python in (("before", before_python), ("after", sys.executable)):
            log(f"params side by side: run {i + 1}/{alternations}, {side} ({python})")
            runs[side].append(_run_side(python, sizes, rounds, seconds))
    return {"before_python": before_python, "after_python": sys.executable,
            "alternations": alternations, "rounds": rounds, "seconds": seconds,
            "load_avg": list(os.getloadavg()), "rows": summarize(runs, sizes, log), "runs": runs}


def summarize(runs: dict[str, list[dict]], sizes=PARAMS_SIZES, log=print) -> list[dict]:
    """The side-by-side rows of ``{"before": [bench_params results], "after": [...]}``: per
    measurement the median over each side's runs (a window that published no frame has no
    frame time: its median is left out, its ``fps`` of 0 is kept) and before / after."""

    def med(side, table, key, match):
        vals = [r[key] for run in runs[side] for r in run[table]
                if all(r.get(k) == v for k, v in match.items())]
        vals = [v for v in vals if v is not None and np.isfinite(v)]
        return float(np.median(vals)) if vals else None

    rows = []
    for table, vb, va in _PAIRS:
        accs = ("manual", "balanced") if table == "patch" else ("manual",)
        keys = (("median_ms", "max_ms", "pilot_reruns") if table == "patch"
                else ("frame_ms_median", "frame_ms_p95", "fps", "frames"))
        for N in sizes:
            for acc in accs:
                base = {"n": N} if table == "slider" else {"n": N, "accuracy": acc}
                row = {"measure": table, **base, "before_variant": vb, "after_variant": va}
                for key in keys:
                    b, a = med("before", table, key, {**base, "variant": vb}), \
                        med("after", table, key, {**base, "variant": va})
                    row[key] = {"before": b, "after": a,
                                "ratio": b / a if a and b is not None else None}
                rows.append(row)
                m = row[keys[0]]
                log(f"{table} N={N}{' ' + acc if table == 'patch' else ''} {vb} -> {va}: "
                    f"{keys[0]} {m['before']} -> {m['after']} (x{m['ratio']})")
    return rows


def _fmt(v, digits: int = 1) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def markdown_table(result: dict) -> str:
    """The side-by-side rows of ``result`` (:func:`side_by_side`) as the Markdown table
    docs/performance.md shows: patch to first frame (ms, median over the runs of each run's
    median), pilot reruns per ``rounds`` changes, slider-drag frame time (ms) and frame rate."""
    out = ["| measure | N | step | before -> after (sent) | before | after | before / after |",
           "|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        if r["measure"] == "patch":
            m, reruns = r["median_ms"], r["pilot_reruns"]
            what = (f"patch to first frame, ms (pilot reruns {_fmt(reruns['before'], 0)} -> "
                    f"{_fmt(reruns['after'], 0)} of {result['rounds']})")
            step = r["accuracy"]
        elif r["before_variant"] == "none":
            continue
        else:
            m = r["frame_ms_median"]
            fps = r["fps"]
            what = (f"frame time during a {SLIDER_HZ:.0f} ticks/s drag, ms "
                    f"({_fmt(fps['before'], 0)} -> {_fmt(fps['after'], 0)} frames/s)")
            step = "manual"
        ratio = "-" if m["ratio"] is None else f"{m['ratio']:.2f}"
        out.append(f"| {what} | {r['n']} | {step} | {r['before_variant']} -> "
                   f"{r['after_variant']} | {_fmt(m['before'])} | {_fmt(m['after'])} | {ratio} |")
    return "\n".join(out)


def _main(argv: list[str]) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m tissue_tools.bench.params",
                                description="what a parameter change costs (JSON on stdout)")
    p.add_argument("sizes", nargs="*", type=int, help=f"lattice sides (default {PARAMS_SIZES})")
    p.add_argument("--rounds", type=int, default=7, help="changes per patch row")
    p.add_argument("--seconds", type=float, default=3.0, help="length of each slider window")
    p.add_argument("--before", metavar="PYTHON", help="side by side: the interpreter of the "
                   "checkout to compare with (e.g. main/.venv/bin/python)")
    p.add_argument("--alternations", type=int, default=2, help="side by side: runs per side")
    args = p.parse_args(argv)
    sizes = tuple(args.sizes) or PARAMS_SIZES

    def log(m):
        print(m, file=sys.stderr, flush=True)

    if args.before:
        res = side_by_side(args.before, sizes, args.alternations, args.rounds, args.seconds, log)
    else:
        res = bench_params(sizes, rounds=args.rounds, seconds=args.seconds, log=log)
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":  # python -m tissue_tools.bench.params [--before PYTHON] [N ...]
    sys.exit(_main(sys.argv[1:]))
