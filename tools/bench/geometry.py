"""``tissue bench`` geometry part: the naive surface (solve + evaluate) vs the precomputed
operator per frame (microseconds, medians of interleaved rounds)."""

from __future__ import annotations

import numpy as np

from tissue_tools.bench.common import side_by_side


def bench_geometry(quick, log=print):
    """Rows {"data", "r", "method", "median_us", "speedup"} per frame.

    method: "naive" (solve for the control points, then evaluate), "operator" (the
    precomputed operator applied through its 1-D factors, what the app runs) and
    "W-product" (the same operator as one product with the (R^2, m n) matrix W).
    """
    from tissue.geometry.bezier import naive_surface
    from tissue.geometry.operators import surface_operator

    rows = []
    rs = (16, 64, 256) if quick else (16, 32, 64, 128, 256)
    rng = np.random.default_rng(0)
    for m in (3, 4, 8):
        D = np.stack(np.meshgrid(np.linspace(0, 1, m), np.linspace(0, 1, m), indexing="ij"), -1)
        D = np.concatenate([D, 0.1 * rng.standard_normal((m, m, 1))], -1)
        for R in rs:
            op = surface_operator(m, m, R, R)
            flat = D.reshape(-1, 3)
            med = side_by_side({"naive": lambda D=D, R=R: naive_surface(D, R, R),
                                "operator": lambda D=D, op=op: op.apply(D),
                                "W-product": lambda flat=flat, op=op: np.asarray(op.W @ flat)},
                               rounds=5, block_s=0.01)  # fmt: skip
            for name, t in med.items():
                rows.append({"data": f"{m}x{m}", "r": R, "method": name, "median_us": t * 1e6,
                             "operator_kind": op.method, "speedup": med["naive"] / t})
        log(f"geometry {m}x{m}: " + ", ".join(
            f"R={r['r']} {r['method']} {r['median_us']:.0f}" for r in rows if r["data"] == f"{m}x{m}"))
    return rows
