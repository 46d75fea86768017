"""``tissue bench``: speed side by side, the memory-traffic floor, the auto step choice, stability.

One run measures everything side by side (the machines are shared and noisy:
each comparison interleaves its contenders in rounds, medians are reported,
never single timings):

    explicit    one symplectic-Euler step of an N x N lattice (all four
                families, dynamic law on the structural springs, virtual
                springs, damping), NumPy reference vs the numba kernel (serial
                lattice kernel, serial index-pair kernel "numba-pairs", and
                prange), N = 16, 32, 64, 128, 256 (--quick: 16, 32, 64)
    floor       memory-traffic floor of the explicit step at the largest N:
                bytes that must move per step / bandwidth of a NumPy copy of a
                64 MiB array measured in rounds paired with the kernel
    implicit    one implicit-Euler step (CG), NumPy (scipy) vs numba (matrix-free)
    geometry    naive (solve + evaluate) vs the operator (through its factors, and as
                one product W @ D) per frame, 3x3, 4x4, 8x8 data, R = 16..256
    display     one display frame with the base surface on (relief, normals, fold check)
                from a 16 x 16 lattice, NumPy vs the compiled pass, R = 32, 64, 128, at rest
                and folding
    frame       one interactive frame split into phases (drag, substeps,
                surface, vertex payload) at 32 x 32 physics / 64 x 64 display /
                16 substeps, both backends
    substep_batch  a frame's 16 substeps in one Integrator.steps call vs one
                Integrator.step call each (the compiled backend, heart scene, a drag;
                N = 16, 32; CPU time)
    startup     fresh-process time to the first physics frame (warm numba cache)
    scene_cost  only what a scene requires: families off, virtual off, at rest
    autostep    the automatic choice vs the cheapest hand-tuned setting that
                meets the same tolerance on a drag transient
    step_cost   ns per particle-step of each integrator beside the work policy's
                table (tissue.stepping.budget.COST_NS): :mod:`tissue_tools.bench.step_cost`
    stability   (--stability: the whole matrix; otherwise not run) see
                :func:`stability_matrix`
    peers       (--peers) the project's explicit step beside NumPy (bincount, sparse),
                plain numba, Warp-CPU and Taichi-CPU on the same lattice, N = 64, 128,
                256 (--quick: 16, 32), the memory-traffic floor per size; see
                :mod:`tissue_tools.bench.peers` (Warp / Taichi: the optional extra ``bench``)
    interactive (--peers) frame time of the heart scene at N x N physics, 16 substeps,
                float64 / float32, without and with the frame budget (the largest
                lattice at 60 and 30 frames/s): :mod:`tissue_tools.bench.interactive`

``main(quick, json_path, plot_dir, stability, peers)`` is what ``tissue bench`` calls. One module per
concern: ``common`` (timing helpers, the bench model), ``kernel`` (explicit, floor, implicit),
``geometry``, ``frame`` (frame, startup, scene_cost), ``autostep``, ``stability`` (the matrix,
the dt limits), ``peers`` (the peer kernels), ``report`` (plots, table).
JSON: one object with the lists above (rows ``{"n", "backend", "median_us", ...}``).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from tissue.files import write_file_text
from tissue_tools.bench.autostep import bench_autostep
from tissue_tools.bench.common import jsonable, numba_threads
from tissue_tools.bench.frame import (
    bench_frame,
    bench_scene_cost,
    bench_startup,
    bench_substep_batch,
)
from tissue_tools.bench.geometry import bench_display, bench_geometry
from tissue_tools.bench.kernel import bench_explicit, bench_floor, bench_implicit
from tissue_tools.bench.report import text_table, write_plots
from tissue_tools.bench.stability import dt_limit_table, stability_matrix
from tissue_tools.bench.step_cost import STEP_COST_SIZES, bench_step_cost

__all__ = ["main", "run_bench"]

FULL_SIZES = (16, 32, 64, 128, 256)

QUICK_SIZES = (16, 32, 64)



PEER_SIZES = (64, 128, 256)

QUICK_PEER_SIZES = (16, 32)


def run_bench(quick: bool = False, stability: bool = False, log=print, peers: bool = False) -> dict:
    """All bench parts; returns the JSON-serialisable result."""
    from tissue.physics import fast

    t0 = time.perf_counter()
    sizes = QUICK_SIZES if quick else FULL_SIZES
    result = {"quick": bool(quick), "machine": {"cpus": os.cpu_count(), "numba_threads": numba_threads(),
              "numba": fast.NUMBA_AVAILABLE, "load_avg": list(os.getloadavg())}}  # fmt: skip
    if fast.NUMBA_AVAILABLE:
        result["numba_warmup_s"] = fast.warmup()
    timings = result["part_seconds"] = {}

    def part(name, fn):
        t = time.perf_counter()
        result[name] = fn()
        timings[name] = time.perf_counter() - t

    part("explicit", lambda: bench_explicit(sizes, rounds=5 if quick else 7, log=log,
                                            prange_sizes=(max(sizes),) if quick else None))
    part("floor", lambda: bench_floor(max(sizes), result["explicit"], rounds=15, log=log))
    part("implicit", lambda: bench_implicit(sizes if not quick else (16, 32), rounds=3 if quick else 5, log=log))
    part("geometry", lambda: bench_geometry(quick, log=log))
    part("display", lambda: bench_display(quick, log=log))
    part("frame", lambda: bench_frame(rounds=5 if quick else 7, log=log))
    part("substep_batch", lambda: bench_substep_batch(rounds=5 if quick else 9, log=log))
    part("startup", lambda: bench_startup(repeats=1 if quick else 3, log=log))
    part("scene_cost", lambda: bench_scene_cost(N=32 if quick else 64, rounds=5, log=log))
    part("autostep", lambda: bench_autostep(quick, log=log))
    part("step_cost", lambda: bench_step_cost((16, 32) if quick else STEP_COST_SIZES,
                                              seconds=0.2 if quick else 1.0, log=log))  # fmt: skip
    if peers:
        from tissue_tools.bench.interactive import INTERACTIVE_SIZES, bench_interactive
        from tissue_tools.bench.peers import bench_peers

        part("peers", lambda: bench_peers(QUICK_PEER_SIZES if quick else PEER_SIZES,
                                          rounds=5 if quick else 7, log=log))  # fmt: skip
        part("interactive", lambda: bench_interactive((16, 32) if quick else INTERACTIVE_SIZES,
                                                      frames=3 if quick else 9, log=log))  # fmt: skip
    if stability:
        log("stability matrix:")
        part("stability", lambda: stability_matrix(quick=False, log=log))
        log("dt limits:")
        part("dt_limits", lambda: dt_limit_table(quick=False, log=log))
    log("part seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()))
    result["elapsed_s"] = time.perf_counter() - t0
    return result


def main(quick: bool = False, json_path=None, plot_dir=None, stability: bool = False,
         peers: bool = False) -> int:  # fmt: skip
    """``tissue bench``: run, write the JSON (file or stdout), plots; exit code 0 (1 if a
    stability case FAILed)."""

    def log(msg):
        print(msg, file=sys.stderr if json_path is None else sys.stdout, flush=True)

    result = jsonable(run_bench(quick=quick, stability=stability, log=log, peers=peers))
    log(text_table(result))
    text = json.dumps(result, indent=1)
    if json_path is None:
        print(text)
    else:
        write_file_text(json_path, text)
        log(f"wrote {json_path}")
    if plot_dir is not None:
        for p in write_plots(result, Path(plot_dir)):
            log(f"wrote {p}")
    fails = [r for r in result.get("stability", []) if r.get("outcome") == "FAIL"]
    bad_dt = [r for r in result.get("dt_limits", []) if not r.get("within_10pct")]
    if fails or bad_dt:
        log(f"stability: {len(fails)} FAIL case(s), {len(bad_dt)} dt limit(s) off by more than 10 %")
        return 1
    return 0
