"""``tissue bench`` kernel parts: the explicit step (NumPy vs the numba kernels), its
memory-traffic floor, the implicit step (CG). Rows are dicts of microseconds (``median_us``),
bytes, GB/s; see each function.
"""

from __future__ import annotations

import time

import numpy as np

from tissue_tools.bench.common import (
    bench_model,
    measure_bandwidth,
    measure_read_bandwidth,
    numba_threads,
    side_by_side,
    step_fn,
)

#: the NumPy/scipy implicit step is only timed up to this N (it takes seconds per step beyond)
NUMPY_IMPLICIT_MAX_N = 128


#: bytes per spring the step must read: rest, k, c float64, + h for the springs of a dynamic
#: law (the lattice kernel reads no h for linear ones; + 2 x uint32 pair indices for springs
#: the lattice kernel does not cover); a lattice block whose springs share k, c, h reads only
#: rest (FLOOR_REST_BYTES); bytes per particle: x, v read (48) and written (48),
#: anchors + anchor velocity (48), mass + inverse mass (16), fixed flag (1), virtual
#: direction flag read + write (2), relaxation factor read + write (16)
FLOOR_SPRING_BYTES, FLOOR_LAW_BYTES, FLOOR_PAIR_BYTES, FLOOR_REST_BYTES = 24, 8, 8, 8
FLOOR_PARTICLE_BYTES = 48 + 48 + 48 + 16 + 1 + 2 + 16


def _floor_terms(model, kernel=None) -> dict:
    """The spring counts behind :func:`_explicit_floor_bytes`: ``springs``, ``shared`` (in a
    lattice block of ``kernel`` whose springs share k, c, h: rest only), ``with_law`` (the
    others with a dynamic law: + h), ``paired`` (outside the lattice blocks: + index pairs)."""
    s = model.springs
    law = s.law_code != 0
    shared = np.zeros(s.count, bool)
    paired = s.count
    if kernel is not None:
        from tissue.physics.fast.springs import (
            BLOCK_BASE,
            BLOCK_I0,
            BLOCK_I1,
            BLOCK_J0,
            BLOCK_J1,
            COEF_UNIFORM,
        )

        blocks, _generic = kernel.layout()
        covered = 0
        for row, uniform in zip(blocks, kernel.block_coefficients()[:, COEF_UNIFORM], strict=True):
            base = int(row[BLOCK_BASE])
            size = int((row[BLOCK_I1] - row[BLOCK_I0]) * (row[BLOCK_J1] - row[BLOCK_J0]))
            shared[base : base + size] = bool(uniform)
            covered += size
        paired = s.count - int(covered)
    return {"springs": s.count, "shared": int(shared.sum()), "with_law": int((law & ~shared).sum()),
            "paired": paired}  # fmt: skip


def _explicit_floor_bytes(model, kernel=None) -> tuple[int, dict]:
    """``(bytes, the spring counts of _floor_terms)``: what an explicit step must move at least.

    Per spring 24 B (rest, k, c) + 8 B (h) for the springs whose law is not linear; with a
    ``kernel`` (a FastKernel), 8 B (rest) for the springs of its lattice blocks that share
    their k, c, h (``kernel.block_coefficients()``), the spring bytes halved for a float32
    kernel (its float32 parameter copies), and + 8 B of index pairs for the springs outside
    its lattice blocks (all of them without a kernel); per particle 179 B (see
    FLOOR_PARTICLE_BYTES: the state stays float64). The force accumulator and the SoA
    copies are scratch (cache resident row by row), not counted.
    """
    t = _floor_terms(model, kernel)
    spring_bytes = ((t["springs"] - t["shared"]) * FLOOR_SPRING_BYTES + t["shared"] * FLOOR_REST_BYTES
                    + t["with_law"] * FLOOR_LAW_BYTES)  # fmt: skip
    if kernel is not None and kernel.precision == "float32":
        spring_bytes //= 2
    return int(spring_bytes + t["paired"] * FLOOR_PAIR_BYTES + model.n * FLOOR_PARTICLE_BYTES), t


def bench_explicit(sizes, rounds=7, log=print, prange_sizes=None):
    """Rows {"n", "backend", "median_us", "springs", "particles", "speedup", "ns_per_spring"};
    backends numpy, numba (serial lattice kernel), numba-pairs (serial, index pairs only),
    numba-prange (parallel, the banded step: one region) and numba-prange-2regions (parallel,
    the spring and particle passes as two regions: what the banded step replaced)."""
    from tissue.physics import fast
    from tissue.physics.integrators import make_integrator

    rows = []
    threads = numba_threads()
    for N in sizes:
        model, state = bench_model(N)
        fns = {"numpy": step_fn(make_integrator("symplectic", model, backend="numpy"), state, None, 1e-4)}
        if fast.NUMBA_AVAILABLE:
            for label, par, lattice, banded in (("numba", False, True, True), ("numba-pairs", False, False, True),
                                                ("numba-prange", True, True, True),
                                                ("numba-prange-2regions", True, True, False)):  # fmt: skip
                if par and (threads < 2 or (prange_sizes is not None and N not in prange_sizes)):
                    continue
                integ = make_integrator("symplectic", model, backend="numba")
                integ._fast = fast.FastKernel(model, parallel=par, lattice=lattice, banded=banded)
                fns[label] = step_fn(integ, state, None, 1e-4)
        block = 0.05 if N >= 128 else 0.02
        med = side_by_side(fns, rounds=rounds if N < 256 else max(3, rounds - 2), block_s=block)
        for name, t in med.items():
            rows.append({"n": N, "backend": name, "median_us": t * 1e6, "springs": model.springs.count,
                         "particles": model.n, "speedup": med["numpy"] / t,
                         "ns_per_spring": t * 1e9 / max(model.springs.count, 1),
                         "threads": threads if name.startswith("numba-prange") else 1})  # fmt: skip
        log(f"explicit N={N}: " + ", ".join(f"{k} {v * 1e6:.0f} us" for k, v in med.items()))
    return rows


def bench_floor(N, explicit_rows, rounds=9, log=print):
    """Memory-traffic floor of the explicit step at N x N vs the measured kernel.

    floor = bytes the step must move (see _explicit_floor_bytes) / bandwidth. The
    bandwidth is measured in the same rounds as the kernel (paired, so both see the
    same machine load) by copying a 64 MiB array (DRAM, not cache: read + write = 2 x
    size), so per round ``ratio = t_step / (bytes / bandwidth)``; the median of the
    per-round ratios is reported, with the read-only and 256 MiB copy bandwidths for
    context. Each round times the first step after the copy apart (``ratio_cold``: its
    data comes back from DRAM) from the next five (``ratio``: a stepping loop, whose data
    may partly stay in the last-level cache between steps, as in the application).
    (For small N the step's data sits in cache and can beat this DRAM floor.)
    """
    from tissue.physics import fast
    from tissue.physics.integrators import make_integrator

    model, state = bench_model(N)
    integ = make_integrator("symplectic", model, backend="numba") if fast.NUMBA_AVAILABLE else None
    nbytes, t = _explicit_floor_bytes(model, getattr(integ, "_fast", None))
    paired = t["paired"]
    bw_big = measure_bandwidth()
    bw_read = measure_read_bandwidth()
    out = {"n": N, "bytes_per_step": nbytes, "springs": model.springs.count, "particles": model.n,
           "springs_with_pairs": paired, "bandwidth_256MiB_GBps": bw_big / 1e9,
           "read_bandwidth_256MiB_GBps": bw_read / 1e9}  # fmt: skip
    if integ is None:
        return out
    src = np.ones(64 * 2**20 // 8)
    dst = np.empty_like(src)
    step = step_fn(integ, state, None, 1e-4)
    step()
    np.copyto(dst, src)
    t_step, t_cold, t_copy, ratios, cold = [], [], [], [], []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(2):
            np.copyto(dst, src)
        tc = (time.perf_counter() - t0) / 2
        t0 = time.perf_counter()
        step()  # the first step after the copy: its data comes back from DRAM
        t1 = time.perf_counter() - t0
        k = 5
        t0 = time.perf_counter()
        for _ in range(k):
            step()
        ts = (time.perf_counter() - t0) / k
        floor_round = nbytes * tc / (2 * src.nbytes)
        t_copy.append(tc)
        t_step.append(ts)
        t_cold.append(t1)
        ratios.append(ts / floor_round)
        cold.append(t1 / floor_round)
    tc, ts = float(np.median(t_copy)), float(np.median(t_step))
    bw = 2 * src.nbytes / tc
    floor = nbytes / bw
    out.update({"bandwidth_GBps": bw / 1e9, "floor_us": floor * 1e6, "numba_us": ts * 1e6,
                "ratio": float(np.median(ratios)), "ratio_min": float(np.min(ratios)),
                "ratio_max": float(np.max(ratios)), "numba_cold_us": float(np.median(t_cold)) * 1e6,
                "ratio_cold": float(np.median(cold))})  # fmt: skip
    pairs = f" + {paired} x {FLOOR_PAIR_BYTES} B (index pairs)" if paired else ""
    out.update(springs_with_law=t["with_law"], springs_shared=t["shared"])
    out["arithmetic"] = (
        f"{t['shared']} springs sharing their family's k, c, h x {FLOOR_REST_BYTES} B (rest) + "
        f"{t['springs'] - t['shared']} springs x {FLOOR_SPRING_BYTES} B + {t['with_law']} of them dynamic-law x "
        f"{FLOOR_LAW_BYTES} B{pairs} + {model.n} particles x "
        f"{FLOOR_PARTICLE_BYTES} B = {nbytes / 1e6:.2f} MB per step; / {bw / 1e9:.2f} GB/s (np.copyto "
        f"of a 64 MiB array, paired with the kernel, 2 x size per copy; read-only sum of 256 MiB: "
        f"{bw_read / 1e9:.2f} GB/s; 256 MiB copy, likely non-temporal stores: {bw_big / 1e9:.2f} GB/s) "
        f"= {floor * 1e6:.0f} us"
    )
    log(f"floor N={N}: {out['arithmetic']}; numba step {ts * 1e6:.0f} us (steady: steps 2-6 after "
        f"the copy); median paired ratio {out['ratio']:.2f} (min {out['ratio_min']:.2f}, max "
        f"{out['ratio_max']:.2f}); first step after the copy {out['numba_cold_us']:.0f} us = "
        f"{out['ratio_cold']:.2f} x floor")  # fmt: skip
    return out


def bench_implicit(sizes, rounds=5, log=print):
    """Rows {"n", "backend", "median_us", "cg_iterations", "speedup"} for one implicit step (dt 2 ms)."""
    from tissue.physics import fast
    from tissue.physics.integrators import make_integrator

    rows = []
    for N in sizes:
        model, state = bench_model(N)
        fns, integs = {}, {}
        backends = ["numpy"] + (["numba"] if fast.NUMBA_AVAILABLE else [])
        if N > NUMPY_IMPLICIT_MAX_N:  # the scipy reference takes seconds per step there
            backends = [b for b in backends if b != "numpy"]
        for be in backends:
            integs[be] = make_integrator("implicit", model, backend=be, cg_rtol=1e-8)
            fns[be] = step_fn(integs[be], state, None, 2e-3)
        med = side_by_side(fns, rounds=rounds if N < 128 else 3, block_s=0.05)
        for be, t in med.items():
            rows.append({"n": N, "backend": be, "median_us": t * 1e6, "springs": model.springs.count,
                         "cg_iterations": int(integs[be].last_iterations),
                         "speedup": med["numpy"] / t if "numpy" in med else None})
        log(f"implicit N={N}: " + ", ".join(f"{k} {v * 1e6:.0f} us" for k, v in med.items()))
    return rows
