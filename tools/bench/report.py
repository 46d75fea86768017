"""``tissue bench`` output: the plots (PNG, matplotlib) and the text table of a result."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tissue.files import atomic_output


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
    with atomic_output(p) as tmp:
        fig.savefig(tmp, dpi=110)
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
        with atomic_output(p) as tmp:
            fig.savefig(tmp, dpi=110)
        plt.close(fig)
        paths.append(p)
    if result.get("peers", {}).get("rows"):
        paths.append(_peer_plot(result["peers"], plot_dir, plt))
    return paths


def _peer_plot(peers: dict, plot_dir: Path, plt) -> Path:
    """bench_peers.png: time per step of every contender vs N, and the floor per size."""
    fig, ax = plt.subplots(figsize=(7, 4.2))
    rows = peers["rows"]
    for be in dict.fromkeys(r["backend"] for r in rows):
        rs = [r for r in rows if r["backend"] == be]
        style = "o-" if be.startswith("tissue") else "s--"
        ax.loglog([r["n"] for r in rs], [r["median_us"] for r in rs], style, label=be)
    fl = peers.get("floor") or []
    if fl:
        ax.loglog([f["n"] for f in fl], [f["floor_us"] for f in fl], "k*:", ms=10,
                  label=f"memory-traffic floor (float64, {fl[-1]['bandwidth_GBps']:.1f} GB/s)")
    _finish_axis(ax, sorted({r["n"] for r in rows}), "lattice N (N x N particles)",
                 "median time per step (us)", "one explicit step: the project vs its peers (same lattice)")
    fig.tight_layout()
    p = plot_dir / "bench_peers.png"
    with atomic_output(p) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return p


def _fmt(v) -> str:
    return "   -" if v is None else f"{v:4.2f}"


def peer_table(peers: dict) -> str:
    """The peer rows as text: median us per contender and its ratio to the project (float64)."""
    rows = peers.get("rows") or []
    if not rows:
        return "peers: " + "; ".join(f"{k}: {v}" for k, v in peers.get("skipped", {}).items())
    names = list(dict.fromkeys(r["backend"] for r in rows))
    lines = ["peers: one explicit step, median wall us (wall ratio / CPU ratio = time / tissue float64; "
             "> 1: tissue is faster; CPU: the calling thread's, - for Taichi's worker threads):",
             f"  {'N':>4} " + " ".join(f"{b:>22}" for b in names) + "  floor us (GB/s)"]
    floors = {f["n"]: f for f in peers.get("floor", [])}
    for N in sorted({r["n"] for r in rows}):
        rs = {r["backend"]: r for r in rows if r["n"] == N}
        vals = " ".join(f"{rs[b]['median_us']:9.0f} ({rs[b]['ratio_vs_tissue']:4.2f}/{_fmt(rs[b].get('cpu_ratio_vs_tissue'))})"
                        if b in rs else f"{'-':>22}" for b in names)  # fmt: skip
        f = floors.get(N)
        tail = f"  {f['floor_us']:.0f} ({f['bandwidth_GBps']:.1f}); tissue {f['tissue_ratio']:.2f}x floor" if f else ""
        lines.append(f"  {N:>4} {vals}{tail}")
    for k, v in peers.get("skipped", {}).items():
        lines.append(f"  skipped {k}: {v}")
    return "\n".join(lines)


_TABLE_BACKENDS = ("numpy", "numba", "numba-pairs", "numba-prange", "numba-prange-2regions")


def text_table(result: dict) -> str:
    lines = ["explicit step (symplectic), median us (numba-prange: the banded step; -2regions: the passes it replaced):",
             f"  {'N':>4} {'springs':>8} " + " ".join(f"{b:>{max(13, len(b))}}" for b in _TABLE_BACKENDS)
             + "  speedup(best)"]  # fmt: skip
    for N in sorted({r["n"] for r in result["explicit"]}):
        rs = {r["backend"]: r for r in result["explicit"] if r["n"] == N}
        vals = " ".join(f"{rs[b]['median_us']:{max(13, len(b))}.0f}" if b in rs else f"{'-':>{max(13, len(b))}}"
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
    if result.get("substep_batch"):
        lines.append("a frame's 16 substeps (us CPU): one compiled call / steps() a stage at a "
                     "time / one step() call each")
        by = {(r["n"], r["mode"]): r["median_us"] for r in result["substep_batch"]}
        for n in sorted({n for n, _m in by}):
            stages = by.get((n, "stages"), float("nan"))
            lines.append(f"  {n:>4} {by[n, 'batch']:8.0f} / {stages:8.0f} / {by[n, 'each']:8.0f} "
                         f"({by[n, 'each'] / by[n, 'batch']:.2f}x)")
    if result.get("step_cost"):
        lines.append("step cost (ns per particle-step, fastest / median; the work policy's table):")
        for r in result["step_cost"]:
            lines.append(f"  {r['n']:>4} {r['integrator']:>10} {r['min_ns']:7.0f} / {r['median_ns']:7.0f}; "
                         f"table {r['table_ns']:.0f}")
    if result.get("peers"):
        lines.append(peer_table(result["peers"]))
    if result.get("interactive"):
        from tissue_tools.bench.interactive import largest_interactive

        rows = result["interactive"]
        lines.append("interactive (heart scene, 16 substeps, drag): ms/frame full -> with the budget (substeps)")
        for r in rows:
            if "refused" in r:
                lines.append(f"  {r['n']:>4} {r['precision']:>8} refused: {r['refused']}")
                continue
            extra = f" -> {r['budget_ms']:.1f} ({r['substeps_run']})" if "budget_ms" in r else ""
            lines.append(f"  {r['n']:>4} {r['precision']:>8} {r['full_ms']:8.1f}{extra}")
        for prec in dict.fromkeys(r["precision"] for r in rows):
            lines.append(f"  largest {prec}: 60 fps N = {largest_interactive(rows, 60, prec)}, "
                         f"30 fps N = {largest_interactive(rows, 30, prec)}")
    return "\n".join(lines)


def markdown_tables(result: dict) -> str:
    """The peer, floor and interactive tables (markdown) of docs/performance.md from a bench
    result with ``--peers`` (so the page's figures are the committed JSON's)."""
    peers = result.get("peers") or {}
    rows = peers.get("rows") or []
    out = []
    if rows:
        names = list(dict.fromkeys(r["backend"] for r in rows))
        floors = {f["n"]: f for f in peers.get("floor", [])}
        out.append("| N x N | springs | " + " | ".join(names) + " | floor (float64) | tissue / floor |")
        out.append("|---" * (len(names) + 4) + "|")
        for N in sorted({r["n"] for r in rows}):
            rs = {r["backend"]: r for r in rows if r["n"] == N}
            cells = []
            for b in names:
                r = rs.get(b)
                if r is None:
                    cells.append("-")
                    continue
                cpu = r.get("cpu_ratio_vs_tissue")
                ratio = f"{r['ratio_vs_tissue']:.2f}x" + ("" if cpu is None or b == "tissue" else f" / {cpu:.2f}x")
                cells.append(f"{r['median_us']:,.0f} us" + ("" if b == "tissue" else f" ({ratio})"))
            f = floors.get(N, {})
            fl = f"{f['floor_us']:,.0f} us at {f['bandwidth_GBps']:.1f} GB/s" if f else "-"
            ps = f"; per-spring: {f['tissue_per_spring_ratio']:.2f}x" if "tissue_per_spring_ratio" in f else ""
            fr = f"{f['tissue_ratio']:.2f}x (float32: {f['tissue_float32_ratio']:.2f}x{ps})" if f else "-"
            out.append(f"| {N} | {rs['tissue']['springs']:,} | " + " | ".join(cells) + f" | {fl} | {fr} |")
    inter = result.get("interactive") or []
    if inter:
        out.append("")
        out.append("| N x N | precision | ms per frame (16 substeps) | frames/s | with the budget: ms (substeps, model speed) |")
        out.append("|---|---|---|---|---|")
        for r in inter:
            if "refused" in r:
                out.append(f"| {r['n']} | {r['precision']} | refused: {r['refused']} | - | - |")
                continue
            bud = (f"{r['budget_ms']:.1f} ({r['substeps_run']}, {r['speed']:.2f}x)" if "budget_ms" in r else "-")
            out.append(f"| {r['n']} | {r['precision']} | {r['full_ms']:.1f} | {r['fps_full']:.0f} | {bud} |")
    return "\n".join(out)
