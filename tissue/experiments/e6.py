"""E6: re-parameterized vs naive surface - same shape, frame rate over ten runs (SPEC 3, E6).

Both methods turn each data frame ``D`` (m x n x 3, the synthetic sample
sequence) into the R x R surface grid ``S`` (R*R, 3) and share the same
precomputed matrices: the Bernstein collocation matrices ``A_m, A_n`` and the
Bernstein evaluation matrix ``B = kron(B_u, B_v)`` (R*R, m*n) of the grid.
The only difference is the per-frame solve:

    naive:    P = A_m^-1 D A_n^-T   (two np.linalg.solve calls per frame)
              S = B @ P.reshape(m*n, 3)
    reparam:  S = W @ D.reshape(m*n, 3),   W = B kron(A_m^-1, A_n^-1)  (precomputed once)

(``W`` is ``surface_operator(m, n, R, R, "bezier").W``.) Each product writes
into a preallocated (R*R, 3) buffer. One *run* plays all frames once; its
frame rate is frames / wall time (``time.perf_counter``); the same runs are
also timed in process CPU time (``time.process_time``, ``*_cpu_fps``), which
is less disturbed by other load on a shared machine. Runs alternate
between the methods (naive first on even runs, reparam first on odd ones)
after one untimed warm-up pass each; the reported fps is the median over
``repeats`` runs. ``max_abs_diff`` is max |S_naive - S_reparam| over the whole
grid and all frames.

Geometry only: no normals, no rendering (the article's frame rates, about
250 -> 280 fps on its machine, include its rendering).
"""

from __future__ import annotations

import platform
import time
from pathlib import Path

import numpy as np

from tissue.errors import ParameterError

__all__ = ["run", "plot", "summary", "play_naive", "play_reparam"]

ARTICLE_FPS = {"naive": 250.0, "reparam": 280.0}


def play_naive(frames: np.ndarray, am: np.ndarray, an: np.ndarray, b: np.ndarray,
               out: np.ndarray) -> np.ndarray:
    """Naive playback: per frame solve ``A_m P A_n^T = D`` then ``S = B P``.

    frames (F, m, n, 3) float64; am (m, m), an (n, n); b (R*R, m*n); out (R*R, 3)
    buffer, overwritten each frame. Returns out (the last frame's surface).
    """
    _, m, n, _ = frames.shape
    for d in frames:
        x = np.linalg.solve(am, d.reshape(m, n * 3))
        p = np.linalg.solve(an, x.reshape(m, n, 3).transpose(1, 0, 2).reshape(n, m * 3))
        np.matmul(b, p.reshape(n, m, 3).transpose(1, 0, 2).reshape(m * n, 3), out=out)
    return out


def play_reparam(frames: np.ndarray, w: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Re-parameterized playback: per frame ``S = W D``. Shapes as :func:`play_naive`."""
    _, m, n, _ = frames.shape
    for d in frames:
        np.matmul(w, d.reshape(m * n, 3), out=out)
    return out


def _int_option(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ParameterError(f"E6 option {name}: got {value!r}, expected an integer >= {minimum}")
    return int(value)


SCENE = Path(__file__).resolve().parent.parent / "scenes" / "experiments" / "e6.toml"


def run(**options) -> dict:
    """Run E6 and return a JSON-serialisable dict.

    Options (defaults in ``tissue/scenes/experiments/e6.toml``, ``[run]``):
    repeats (runs per method, >= 1), frames (frames per run, >= 1),
    resolution (R, the R x R grid), m, n (lattice of the synthetic sample).
    Keys: max_abs_diff, max_rel_diff, naive_fps, reparam_fps, speedup,
    naive_ms_per_frame, reparam_ms_per_frame, runs {"naive": [...],
    "reparam": [...]} (wall-clock fps per run), cpu_runs, naive_cpu_fps,
    reparam_cpu_fps, cpu_speedup (process-time fps), options, cond_A, article,
    machine, data, note.
    """
    from tissue.data.sample import SAMPLE_LABEL, sample_sequence
    from tissue.experiments.config import experiment_config
    from tissue.geometry.bernstein import collocation_matrix
    from tissue.geometry.bezier import grid_bernstein_matrices
    from tissue.geometry.operators import surface_operator

    cfg = experiment_config(SCENE, options)["run"]
    repeats = _int_option("repeats", cfg["repeats"], 1)
    frames = _int_option("frames", cfg["frames"], 1)
    resolution = _int_option("resolution", cfg["resolution"], 2)
    m = _int_option("m", cfg["m"], 2)
    n = _int_option("n", cfg["n"], 2)

    data = sample_sequence(frames, m, n)
    am, an = collocation_matrix(m), collocation_matrix(n)
    bu, bv = grid_bernstein_matrices(m, n, resolution, resolution)
    b = np.kron(bu, bv)
    w = np.asarray(surface_operator(m, n, resolution, resolution, method="bezier").W)
    out = np.empty((resolution * resolution, 3))

    # same shape: compare every frame over the whole grid
    max_abs = 0.0
    scale = 0.0
    out_naive = np.empty_like(out)
    for k in range(frames):
        play_naive(data[k : k + 1], am, an, b, out_naive)
        play_reparam(data[k : k + 1], w, out)
        max_abs = max(max_abs, float(np.abs(out_naive - out).max()))
        scale = max(scale, float(np.abs(out).max()))

    cpu = {"naive": [], "reparam": []}
    wall = {"naive": [], "reparam": []}

    def timed(name, fn, *args):
        c0, t0 = time.process_time(), time.perf_counter()
        fn(*args)
        t1, c1 = time.perf_counter(), time.process_time()
        wall[name].append(frames / max(t1 - t0, 1e-12))
        cpu[name].append(frames / max(c1 - c0, 1e-12))

    timed("naive", play_naive, data, am, an, b, out)  # warm-up, discarded below
    timed("reparam", play_reparam, data, w, out)
    for store in (cpu, wall):
        for key in store:
            store[key].clear()
    for r in range(repeats):
        if r % 2 == 0:
            timed("naive", play_naive, data, am, an, b, out)
            timed("reparam", play_reparam, data, w, out)
        else:
            timed("reparam", play_reparam, data, w, out)
            timed("naive", play_naive, data, am, an, b, out)
    naive_runs, reparam_runs = wall["naive"], wall["reparam"]
    naive_fps = float(np.median(naive_runs))
    reparam_fps = float(np.median(reparam_runs))
    return {
        "experiment": "E6",
        "max_abs_diff": max_abs,
        "max_rel_diff": max_abs / scale if scale > 0 else 0.0,
        "naive_fps": naive_fps,
        "reparam_fps": reparam_fps,
        "speedup": reparam_fps / naive_fps,
        "naive_ms_per_frame": 1000.0 / naive_fps,
        "reparam_ms_per_frame": 1000.0 / reparam_fps,
        "runs": {"naive": [float(x) for x in naive_runs],
                 "reparam": [float(x) for x in reparam_runs]},
        "cpu_runs": {"naive": [float(x) for x in cpu["naive"]],
                     "reparam": [float(x) for x in cpu["reparam"]]},
        "naive_cpu_fps": float(np.median(cpu["naive"])),
        "reparam_cpu_fps": float(np.median(cpu["reparam"])),
        "cpu_speedup": float(np.median(cpu["reparam"]) / np.median(cpu["naive"])),
        "options": {"repeats": repeats, "frames": frames, "resolution": resolution, "m": m, "n": n},
        "cond_A": [float(np.linalg.cond(am)), float(np.linalg.cond(an))],
        "article": {**ARTICLE_FPS, "note": "approximate values from the article (its machine, "
                    "its rendering included); for shape only, not comparable"},
        "machine": {"python": platform.python_version(), "numpy": np.__version__,
                    "platform": platform.platform(), "processor": platform.machine()},
        "data": SAMPLE_LABEL,
        "note": "geometry only (surface points, no normals, no rendering); both methods use "
                "the same precomputed Bernstein matrices, the naive one adds two "
                "np.linalg.solve calls per frame",
    }


def plot(result: dict, path) -> None:
    """Draw the fps of both methods per run (the article's Figure 10 style) to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    naive = result["runs"]["naive"]
    reparam = result["runs"]["reparam"]
    runs = np.arange(1, len(naive) + 1)
    fig, ax = plt.subplots(figsize=(7.0, 4.2), dpi=120)
    ax.plot(runs, reparam, "o-", color="#c0392b", label=f"re-parameterized, S = W D "
            f"(median {result['reparam_fps']:.0f} fps)")
    ax.plot(runs, naive, "s-", color="#2c3e50", label=f"naive, solve per frame "
            f"(median {result['naive_fps']:.0f} fps)")
    ax.axhline(result["reparam_fps"], color="#c0392b", lw=0.8, ls="--")
    ax.axhline(result["naive_fps"], color="#2c3e50", lw=0.8, ls="--")
    ax.set_xlabel("run")
    ax.set_ylabel("frames per second")
    ax.set_xticks(runs)
    ax.set_ylim(bottom=0, top=max(max(naive), max(reparam)) * 1.25)
    opts = result.get("options", {})
    ax.set_title(
        f"E6: {opts.get('frames', '?')} frames, {opts.get('m', '?')}x{opts.get('n', '?')} lattice, "
        f"{opts.get('resolution', '?')}x{opts.get('resolution', '?')} grid - speedup "
        f"{result['speedup']:.2f}x, max |diff| {result['max_abs_diff']:.1e}",
        fontsize=9,
    )
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def summary(result: dict) -> str:
    """A few human-readable lines for the CLI."""
    o = result["options"]
    return "\n".join([
        f"E6 re-parameterized vs naive surface ({o['frames']} frames, {o['m']}x{o['n']} lattice, "
        f"{o['resolution']}x{o['resolution']} grid, {o['repeats']} runs; {result['data']})",
        f"  same shape: max |naive - reparam| = {result['max_abs_diff']:.3g} "
        f"(relative {result['max_rel_diff']:.3g})",
        f"  naive   : {result['naive_fps']:10.0f} fps (median wall clock), "
        f"{result['naive_cpu_fps']:10.0f} fps (CPU time)",
        f"  reparam : {result['reparam_fps']:10.0f} fps (median wall clock), "
        f"{result['reparam_cpu_fps']:10.0f} fps (CPU time)",
        f"  speedup : {result['speedup']:.2f}x wall, {result['cpu_speedup']:.2f}x CPU "
        f"(article: about {ARTICLE_FPS['reparam'] / ARTICLE_FPS['naive']:.2f}x, rendering included)",
    ])
