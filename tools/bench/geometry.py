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


def bench_display(quick, log=print):
    """Rows {"r", "state", "method", "median_us", "speedup"}: one display frame with the
    base surface on (relief along the normals, fold check; what every session computes per
    frame) from a 16 x 16 physics lattice, the NumPy path vs the compiled pass
    (:mod:`tissue.geometry.display_kernel`), at rest and with the relief folding over a dent.
    """
    from tissue.geometry.base_surface import generated_prior
    from tissue.geometry.display_kernel import NUMBA_AVAILABLE
    from tissue.geometry.surface import DisplaySurface

    if not NUMBA_AVAILABLE:
        log("display: numba not importable, no compiled pass to compare")
        return []
    u, v = np.meshgrid(np.linspace(0, 9, 16), np.linspace(0, 9, 16), indexing="ij")
    flat = np.stack([u, v, 0.3 * np.sin(u) * np.cos(v)], axis=-1)
    dent = flat.copy()
    dent[..., 2] -= 4.0 * np.exp(-((u - 4.8) ** 2 + (v - 4.8) ** 2) / (2 * 0.6 ** 2))
    rows = []
    for R in ((32, 64) if quick else (32, 64, 128)):
        for state, lat, relief in (("rest", flat, 1.0), ("folding", dent, 20.0)):
            disp = DisplaySurface(16, 16, R, generated_prior())
            disp._offsets = disp.base_offsets * relief  # a relief this high folds over the dent

            def run(compiled, disp=disp, lat=lat):
                disp.compiled = compiled
                disp.evaluate(lat)

            med = side_by_side({"numpy": lambda run=run: run(False),
                                "compiled": lambda run=run: run(True)}, rounds=5, block_s=0.01)
            for name, t in med.items():
                rows.append({"r": R, "state": state, "method": name, "median_us": t * 1e6,
                             "speedup": med["numpy"] / t})
            log(f"display R={R} {state}: numpy {med['numpy'] * 1e6:.0f} us, compiled "
                f"{med['compiled'] * 1e6:.0f} us ({med['numpy'] / med['compiled']:.1f}x)")
    return rows
