"""``tissue bench`` output: the plots (PNG, matplotlib) and the text table of a result."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _finish_axis(ax, ticks, xlabel: str, ylabel: str, title: str) -> None:
    """Log-log axis of a bench plot: the measured sizes as ticks, labels, grid, legend."""
    ax.set_xticks(ticks, [str(t) for t in ticks])
    ax.minorticks_off()
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)


def write_plots(result: dict, plot_dir: Path) -> list:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plot_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    ax = axes[0]
    for be in sorted({r["backend"] for r in result["explicit"]}):
        rs = [r for r in result["explicit"] if r["backend"] == be]
        ax.loglog([r["n"] for r in rs], [r["median_us"] for r in rs], "o-", label=f"explicit {be}")
    for be in sorted({r["backend"] for r in result["implicit"]}):
        rs = [r for r in result["implicit"] if r["backend"] == be]
        ax.loglog([r["n"] for r in rs], [r["median_us"] for r in rs], "s--", label=f"implicit {be}")
    fl = result.get("floor")
    if fl:
        ax.loglog([fl["n"]], [fl["floor_us"]], "k*", ms=12, label="memory-traffic floor")
    _finish_axis(ax, sorted({r["n"] for r in result["explicit"]}), "lattice N (N x N particles)",
                 "median time per step (us)", "one step, median of interleaved rounds")
    ax = axes[1]
    for k, data in enumerate(sorted({r["data"] for r in result["geometry"]})):
        for meth, style in (("naive", "o-"), ("operator", "s--"), ("W-product", "^:")):
            rs = [r for r in result["geometry"] if r["data"] == data and r["method"] == meth]
            if rs:
                ax.loglog([r["r"] for r in rs], [r["median_us"] for r in rs], style, color=f"C{k}",
                          label=f"{data} {meth}")  # fmt: skip
    _finish_axis(ax, sorted({r["r"] for r in result["geometry"]}), "display resolution R (R x R)",
                 "median time per frame (us)", "surface per frame: naive vs operator (factors / one W product)")
    fig.tight_layout()
    p = plot_dir / "bench_speed.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    if result.get("frame"):
        fig, ax = plt.subplots(figsize=(7, 4))
        phases = ["drag", "substeps", "surface", "payload", "frame_total"]
        bes = sorted({r["backend"] for r in result["frame"] if r["phase"] in phases})
        w = 0.8 / max(len(bes), 1)
        for k, be in enumerate(bes):
            vals = [next(r["median_us"] for r in result["frame"] if r["phase"] == ph and r["backend"] == be)
                    for ph in phases]
            ax.bar(np.arange(len(phases)) + k * w, vals, w, label=be)
        ax.set_xticks(np.arange(len(phases)) + 0.4 - w / 2, phases)
        ax.set_yscale("log")
        ax.set_ylabel("median us")
        ax.set_title("interactive frame: 32x32 physics, 64x64 display, 16 substeps, drag")
        ax.legend()
        fig.tight_layout()
        p = plot_dir / "bench_frame.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


_TABLE_BACKENDS = ("numpy", "numba", "numba-pairs", "numba-prange")


def text_table(result: dict) -> str:
    lines = ["explicit step (symplectic), median us:",
             f"  {'N':>4} {'springs':>8} " + " ".join(f"{b:>13}" for b in _TABLE_BACKENDS)
             + "  speedup(best)"]  # fmt: skip
    for N in sorted({r["n"] for r in result["explicit"]}):
        rs = {r["backend"]: r for r in result["explicit"] if r["n"] == N}
        vals = " ".join(f"{rs[b]['median_us']:13.0f}" if b in rs else f"{'-':>13}"
                        for b in _TABLE_BACKENDS)  # fmt: skip
        best = max(r["speedup"] for b, r in rs.items() if b != "numpy") if len(rs) > 1 else 1.0
        lines.append(f"  {N:>4} {rs['numpy']['springs']:>8} {vals}  {best:6.1f}x")
    if result.get("floor"):
        fl = result["floor"]
        lines.append(f"floor N={fl['n']}: {fl.get('arithmetic', '')}; numba step {fl.get('numba_us', float('nan')):.0f} us"
                     f" = {fl.get('ratio', float('nan')):.2f} x floor (median of paired rounds; the first step"
                     f" after the copy: {fl.get('ratio_cold', float('nan')):.2f} x)")
    lines.append("implicit step (CG), median us:")
    for N in sorted({r["n"] for r in result["implicit"]}):
        rs = {r["backend"]: r for r in result["implicit"] if r["n"] == N}
        lines.append(f"  {N:>4} " + ", ".join(f"{b} {r['median_us']:.0f} ({r['cg_iterations']} it)"
                                               for b, r in rs.items()))
    return "\n".join(lines)
