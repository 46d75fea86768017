"""``tissue bench --peers``: the project's explicit step beside what a user would pick instead.

The peers step the SAME spring lattice as the bench model (:func:`bench_model`: the same
spring count and layout, the same rest lengths, per-spring stiffness and damping, masses,
fixed corners) with their natural model, one symplectic-Euler step::

    spring s = (a, b):  g = k_s (l - l0_s) + c_s (v_b - v_a).e,   e = (x_b - x_a) / l
                        F_a += g e,  F_b -= g e
    particle i:         F_i += -K_v (x_i - x0_i) - c_v v_i - gamma m_i v_i
                        v' = v + F / m dt,  x' = x + v' dt      (fixed: inverse mass 0)

(linear law everywhere, linear virtual springs K_v = 1, c_v = 0.1, gamma = 1/s, m = 0.01;
forces in model units, lengths as the lattice, dt = 1e-4 s). The project's row is its
richer model (dynamic law on the structural springs, creep / relax virtual springs with
direction flags, the finiteness check) through ``make_integrator("symplectic", backend=
"numba")`` as a user gets it (the automatic serial / parallel choice; ``tissue-serial``: the
serial kernel forced, beside it). Its families share one k, c, h each (the default: the
sliders set a family), which the kernel reads once per lattice block instead of per spring;
``tissue-per-spring`` gives every spring its own k and c (within 10 % of its family's) so the
kernel reads the per-spring arrays, as the peers do.

Peers (each written as its own documentation writes a mass-spring step, as fast as it allows):

* ``numpy-bincount``: the forces of all springs as (S,) arrays, scattered by three
  ``np.bincount(..., weights=, minlength=N)`` calls per end;
* ``numpy-sparse``: the same scatter as one product with the (N, S) signed incidence matrix
  (scipy.sparse CSR, built once);
* ``numba-plain``: a plain ``@njit`` loop over the index pairs with ``+=`` scatter, then a
  particle loop (what the numba documentation's examples look like; serial);
* ``warp-cpu`` (optional extra ``bench``: warp-lang): a ``@wp.kernel`` over the springs with
  ``wp.atomic_add`` / ``wp.atomic_sub``, then an integrate kernel over the particles that
  also zeroes the force; launched through ``wp.launch(..., record_cmd=True)`` Launch objects
  (CUDA graphs / ScopedCapture exist only for CUDA devices; on the CPU a recorded launch is
  what cuts the per-launch argument packing);
* ``taichi-cpu`` (optional extra ``bench``: taichi): ``ti.init(arch=ti.cpu)``, Vector
  fields, one ``@ti.kernel`` with the spring loop (``+=`` on fields: atomic adds) and one
  with the particle loop, ``ti.sync()`` after each step (taichi parallelises the outermost
  loops over its CPU threads).

All in float64 (the project's library precision), and ``warp-cpu-float32`` (the same Warp
kernels on vec3f / float32) beside the project's ``precision=float32`` row
(``tissue-float32``: float32 spring path, float64 state). Compile / JIT time is measured separately (first call) and
reported as ``compile_s``; timings are medians of interleaved rounds (``side_by_side``).
Without warp / taichi their rows are skipped with a message (``skipped`` rows).
"""

from __future__ import annotations

import contextlib
import sys
import time

import numpy as np

from tissue_tools.bench.common import bench_model, measure_bandwidth, side_by_side, step_fn

__all__ = ["PEER_NAMES", "PeerLattice", "bench_peers", "peer_lattice", "peer_steppers"]

#: every peer row, in table order
PEER_NAMES = ("numpy-bincount", "numpy-sparse", "numba-plain", "warp-cpu", "warp-cpu-float32", "taichi-cpu")

#: the peers' linear virtual spring and damping (force units per length, per velocity; 1/s)
PEER_KV, PEER_CV, PEER_GAMMA = 1.0, 0.1, 1.0

#: peers whose loops run on their own worker threads (their calling thread's CPU time is not
#: their cost: no cpu_us for them)
MULTITHREADED_PEERS = ("taichi-cpu",)

#: the step the peers and the project take (s)
PEER_DT = 1e-4


class PeerLattice:
    """The bench lattice as plain arrays: pairs (S, 2) int32, rest / k / c (S,) float64,
    x0 (N, 3) rest positions, x / v (N, 3) the start state, m / inv_m (N,) float64
    (inv_m 0 for fixed particles)."""

    def __init__(self, model, state):
        s = model.springs
        self.pairs = np.ascontiguousarray(s.pairs, dtype=np.int32)
        self.rest = s.rest.copy()
        self.k = s.k.copy()
        self.c = s.c.copy()
        self.x0 = model.rest.copy()
        self.x = state.x.copy()
        self.v = state.v.copy()
        self.m = model.mass.copy()
        self.inv_m = model.inv_mass.copy()
        self.n = model.n
        self.springs = s.count


def peer_lattice(N: int) -> PeerLattice:
    """The peers' view of ``bench_model(N)``."""
    return PeerLattice(*bench_model(N))


# ----------------------------------------------------------------- NumPy


def _numpy_particles(L, x, v, Fx, Fy, Fz, dt):
    F = np.stack([Fx, Fy, Fz], axis=1)
    F -= PEER_KV * (x - L.x0) + (PEER_CV + PEER_GAMMA * L.m[:, None]) * v
    v += F * (L.inv_m[:, None] * dt)
    x += v * dt


def _spring_scalars(L, x, v):
    a, b = L.pairs[:, 0], L.pairs[:, 1]
    d = x[b] - x[a]
    ln = np.sqrt(np.einsum("ij,ij->i", d, d))
    e = d / ln[:, None]
    g = L.k * (ln - L.rest) + L.c * np.einsum("ij,ij->i", v[b] - v[a], e)
    return e * g[:, None]


def numpy_bincount_step(L: PeerLattice):
    """One symplectic step with np.bincount scatter (state in place)."""
    x, v = L.x.copy(), L.v.copy()
    a, b, n = L.pairs[:, 0], L.pairs[:, 1], L.n

    def step():
        f = _spring_scalars(L, x, v)
        F = [np.bincount(a, f[:, q], n) - np.bincount(b, f[:, q], n) for q in range(3)]
        _numpy_particles(L, x, v, *F, PEER_DT)

    return step, (x, v)


def numpy_sparse_step(L: PeerLattice):
    """One symplectic step with the scatter as a sparse (N, S) incidence product (state in place)."""
    import scipy.sparse as sp

    x, v = L.x.copy(), L.v.copy()
    S = L.springs
    rows = np.concatenate([L.pairs[:, 0], L.pairs[:, 1]])
    cols = np.concatenate([np.arange(S), np.arange(S)])
    D = sp.csr_matrix((np.concatenate([np.ones(S), -np.ones(S)]), (rows, cols)), shape=(L.n, S))

    def step():
        F = D @ _spring_scalars(L, x, v)
        _numpy_particles(L, x, v, F[:, 0], F[:, 1], F[:, 2], PEER_DT)

    return step, (x, v)


# ----------------------------------------------------------------- plain numba


def _numba_plain_kernels():
    from numba import njit

    @njit(cache=False)
    def springs(x, v, pairs, rest, k, c, f):
        for s in range(len(pairs)):
            a, b = pairs[s, 0], pairs[s, 1]
            d0, d1, d2 = x[b, 0] - x[a, 0], x[b, 1] - x[a, 1], x[b, 2] - x[a, 2]
            ln = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            e0, e1, e2 = d0 / ln, d1 / ln, d2 / ln
            g = k[s] * (ln - rest[s]) + c[s] * ((v[b, 0] - v[a, 0]) * e0 + (v[b, 1] - v[a, 1]) * e1
                                                + (v[b, 2] - v[a, 2]) * e2)  # fmt: skip
            f[a, 0] += g * e0
            f[a, 1] += g * e1
            f[a, 2] += g * e2
            f[b, 0] -= g * e0
            f[b, 1] -= g * e1
            f[b, 2] -= g * e2

    @njit(cache=False)
    def particles(x, v, x0, m, inv_m, f, kv, cv, gamma, dt):
        for i in range(len(x)):
            for q in range(3):
                fq = f[i, q] - kv * (x[i, q] - x0[i, q]) - (cv + gamma * m[i]) * v[i, q]
                f[i, q] = 0.0
                v[i, q] += fq * inv_m[i] * dt
                x[i, q] += v[i, q] * dt

    return springs, particles


def numba_plain_step(L: PeerLattice):
    springs, particles = _numba_plain_kernels()
    x, v, f = L.x.copy(), L.v.copy(), np.zeros((L.n, 3))

    def step():
        springs(x, v, L.pairs, L.rest, L.k, L.c, f)
        particles(x, v, L.x0, L.m, L.inv_m, f, PEER_KV, PEER_CV, PEER_GAMMA, PEER_DT)

    return step, (x, v)


# ----------------------------------------------------------------- Warp (CPU)


def warp_step(L: PeerLattice, precision: str = "float64"):
    """Warp on the CPU: spring kernel with atomics + integrate kernel, recorded launches
    (the kernels: :mod:`tissue_tools.bench.peers_warp`)."""
    import warp as wp

    from tissue_tools.bench.peers_warp import warp_kernels

    wp.config.quiet = True
    with contextlib.redirect_stdout(sys.stderr):  # warp's banner would corrupt JSON on stdout
        wp.init()
    springs, integrate, vec, scal = warp_kernels(precision)
    npf = np.float32 if precision == "float32" else np.float64
    dev = "cpu"
    x = wp.array(L.x.astype(npf), dtype=vec, device=dev)
    v = wp.array(L.v.astype(npf), dtype=vec, device=dev)
    x0 = wp.array(L.x0.astype(npf), dtype=vec, device=dev)
    pairs = wp.array(L.pairs, dtype=wp.int32, device=dev)
    rest, ke, kd, m, inv_m = (wp.array(a.astype(npf), dtype=scal, device=dev)
                              for a in (L.rest, L.k, L.c, L.m, L.inv_m))  # fmt: skip
    f = wp.zeros(L.n, dtype=vec, device=dev)
    c1 = wp.launch(springs, dim=L.springs, inputs=[x, v, pairs, rest, ke, kd, f], device=dev, record_cmd=True)
    c2 = wp.launch(integrate, dim=L.n, inputs=[x, v, x0, m, inv_m, f, scal(PEER_KV), scal(PEER_CV),
                   scal(PEER_GAMMA), scal(PEER_DT)], device=dev, record_cmd=True)  # fmt: skip

    def step():
        c1.launch()
        c2.launch()

    return step, (x, v)


def warp32_step(L: PeerLattice):
    """:func:`warp_step` in float32 (vec3f): the peer of the project's float32 path."""
    return warp_step(L, "float32")


# ----------------------------------------------------------------- Taichi (CPU)


def taichi_step(L: PeerLattice):
    """Taichi on the CPU: fields, a spring kernel with atomic adds and a particle kernel."""
    import taichi as ti

    ti.init(arch=ti.cpu, default_fp=ti.f64, log_level=ti.WARN)
    n, S = L.n, L.springs
    x = ti.Vector.field(3, ti.f64, n)
    v = ti.Vector.field(3, ti.f64, n)
    x0 = ti.Vector.field(3, ti.f64, n)
    f = ti.Vector.field(3, ti.f64, n)
    m = ti.field(ti.f64, n)
    inv_m = ti.field(ti.f64, n)
    pairs = ti.Vector.field(2, ti.i32, S)
    rest, ke, kd = ti.field(ti.f64, S), ti.field(ti.f64, S), ti.field(ti.f64, S)
    for fld, arr in ((x, L.x), (v, L.v), (x0, L.x0), (m, L.m), (inv_m, L.inv_m), (pairs, L.pairs),
                     (rest, L.rest), (ke, L.k), (kd, L.c)):  # fmt: skip
        fld.from_numpy(arr)
    kv, cv, gamma, dt = PEER_KV, PEER_CV, PEER_GAMMA, PEER_DT

    @ti.kernel
    def springs():
        for s in range(S):
            a, b = pairs[s][0], pairs[s][1]
            d = x[b] - x[a]
            ln = d.norm()
            e = d / ln
            g = ke[s] * (ln - rest[s]) + kd[s] * (v[b] - v[a]).dot(e)
            f[a] += g * e
            f[b] -= g * e

    @ti.kernel
    def integrate():
        for i in range(n):
            fi = f[i] - kv * (x[i] - x0[i]) - (cv + gamma * m[i]) * v[i]
            f[i] = ti.Vector([0.0, 0.0, 0.0])
            v[i] += fi * inv_m[i] * dt
            x[i] += v[i] * dt

    def step():
        springs()
        integrate()
        ti.sync()

    def state():
        return x.to_numpy(), v.to_numpy()

    return step, state


_PEER_BUILDERS = {
    "numpy-bincount": numpy_bincount_step,
    "numpy-sparse": numpy_sparse_step,
    "numba-plain": numba_plain_step,
    "warp-cpu": warp_step,
    "warp-cpu-float32": warp32_step,
    "taichi-cpu": taichi_step,
}

#: the optional extra each peer needs (pip name of the package)
_PEER_EXTRA = {"warp-cpu": "warp-lang", "warp-cpu-float32": "warp-lang", "taichi-cpu": "taichi"}


def peer_steppers(L: PeerLattice, names=PEER_NAMES, log=print) -> tuple[dict, dict, dict]:
    """``(steppers name -> callable, compile seconds, skipped name -> reason)``.

    The compile time is the builder plus the first step (JIT); a peer whose package does not
    import is skipped with a reason naming the ``bench`` extra.
    """
    fns, compile_s, skipped = {}, {}, {}
    for name in names:
        t0 = time.perf_counter()
        try:
            fn, _state = _PEER_BUILDERS[name](L)
        except ImportError as exc:
            skipped[name] = (f"{_PEER_EXTRA.get(name, name)} is not installed "
                             f"(pip install 'tissue-sim[bench]'): {exc}")  # fmt: skip
            log(f"peers: {name} skipped: {skipped[name]}")
            continue
        with contextlib.redirect_stdout(sys.stderr):  # warp's module build log
            fn()
        compile_s[name] = time.perf_counter() - t0
        fns[name] = fn
    return fns, compile_s, skipped


def _project_steppers(N: int, precisions=("float64", "float32")) -> tuple[dict, dict]:
    """The project's symplectic step on bench_model(N) as a user gets it (the automatic thread
    choice, :mod:`tissue.physics.fast.threads`) per precision, and the serial kernel beside it:
    ``(name -> stepper, precision -> FastKernel)``; names ``tissue``, ``tissue-float32`` (auto)
    ``tissue-serial`` (float64, serial passes forced) and ``tissue-per-spring`` (auto, float64,
    every spring its own k and c: the per-spring arrays read like the peers read theirs; the
    bench model's families otherwise share one k, c, h each, read once per lattice block)."""
    from tissue.physics import fast
    from tissue.physics.integrators import make_integrator

    model, state = bench_model(N)
    fns, kerns = {}, {}
    for prec in precisions:
        integ = make_integrator("symplectic", model, backend="numba", precision=prec)
        kerns[prec] = integ._fast  # the default kernel: TISSUE_THREADS / the measured choice
        fns["tissue" if prec == "float64" else f"tissue-{prec}"] = step_fn(integ, state, None, PEER_DT)
    ser = make_integrator("symplectic", model, backend="numba")
    ser._fast = fast.FastKernel(model, parallel=False)
    fns["tissue-serial"] = step_fn(ser, state, None, PEER_DT)
    # every spring its own k and c (within 10 % of its family's), as the peers read them:
    # the kernel then reads the (S,) arrays instead of one value per lattice block
    regions, rstate = bench_model(N)
    rng = np.random.default_rng(1)
    for name, sl in regions.families.items():
        jitter = rng.uniform(0.9, 1.1, sl.stop - sl.start)
        regions.set_family_values(name, k=regions.springs.k[sl] * jitter, c=regions.springs.c[sl] * jitter)
    integ = make_integrator("symplectic", regions, backend="numba")
    kerns["per-spring"] = integ._fast
    fns["tissue-per-spring"] = step_fn(integ, rstate, None, PEER_DT)
    for prec, name in (("float64", "tissue"), ("float32", "tissue-float32"), ("per-spring", "tissue-per-spring")):
        if prec in kerns:
            settle(fns[name], kerns[prec])
    return fns, kerns


def settle(fn, kernel, max_s: float = 3.0) -> None:
    """Step ``fn`` alone until ``kernel``'s thread choice has settled (at most ``max_s``),
    as it does in an application that steps only its own model, then keep that choice
    through the interleaved rounds (no drift re-check, no 20 s re-check): inside them the
    serial window also sees the other contenders' threads (Taichi's keep both cores busy)
    and reads the machine as busy. Measured (two peer runs at N = 64 / 128): the first
    calibration took parallel at 0.75-0.8x serial, and a re-check in the rounds then settled
    serial (its serial window at 1.5x the true serial step) for the rest of the run."""
    t0 = time.perf_counter()
    ch = kernel.choice
    while (ch.phase == "calibrating" or ch.retry) and time.perf_counter() - t0 < max_s:
        fn()  # (an inconclusive trial is retried after retry_s, as in the application)
    ch.recheck_s = ch.drift = ch.retry_s = float("inf")


def bench_peers(sizes=(64, 128, 256), rounds=7, log=print, names=PEER_NAMES) -> dict:
    """The peer comparison: ``{"rows": [...], "skipped": {...}, "floor": [...]}``.

    rows ``{"n", "backend", "median_us", "springs", "particles", "compile_s",
    "ratio_vs_tissue", "cpu_us", "cpu_ratio_vs_tissue"}`` (peer time / the project's float64
    time as a user gets it, ``tissue``: > 1 means the project is faster; ``cpu_*``: the
    calling thread's CPU time, robust under load, over the serial kernel's (``tissue-serial``),
    None for what runs on worker threads: Taichi, and a ``tissue`` row whose thread choice
    ended parallel); floor rows ``{"n", "threads", "bytes_per_step", "bandwidth_GBps",
    "floor_us", "tissue_ratio", "tissue_float32_ratio", "tissue_per_spring_ratio", ...}`` (each
    row against the bytes its own kernel must move) with the bandwidth of a 64 MiB copy
    measured right after that size's rounds (see bench_floor for the byte count) and
    ``threads`` the thread choice each ``tissue`` row ended with (``choice.describe()``).
    """
    from tissue.physics import fast
    from tissue_tools.bench.kernel import _explicit_floor_bytes

    if not fast.NUMBA_AVAILABLE:
        return {"rows": [], "skipped": {"all": "numba is not importable"}, "floor": []}
    rows, floors, skipped = [], [], {}
    for N in sizes:
        L = peer_lattice(N)
        fns, kerns = _project_steppers(N)
        peers, compile_s, skip = peer_steppers(L, names, log=log)
        skipped.update(skip)
        fns.update(peers)
        block = 0.05 if N >= 128 else 0.02
        cpu = {}
        med = side_by_side(fns, rounds=rounds if N < 256 else max(3, rounds - 2), block_s=block, cpu=cpu,
                           shuffle=True)  # fmt: skip
        base = med["tissue"]
        par = {f"tissue{'' if p == 'float64' else '-' + p}" for p, k in kerns.items() if k.parallel}
        for name, t in med.items():
            threaded = name in MULTITHREADED_PEERS or name in par  # loops on worker threads
            rows.append({"n": N, "backend": name, "median_us": t * 1e6, "springs": L.springs,
                         "particles": L.n, "compile_s": compile_s.get(name),
                         "ratio_vs_tissue": t / base,
                         "cpu_us": None if threaded else cpu[name] * 1e6,
                         "cpu_ratio_vs_tissue": None if threaded else cpu[name] / cpu["tissue-serial"]})  # fmt: skip
        bw = measure_bandwidth(mib=64)
        b64 = _explicit_floor_bytes(kerns["float64"].model, kerns["float64"])[0]
        b32 = _explicit_floor_bytes(kerns["float32"].model, kerns["float32"])[0]
        bps = _explicit_floor_bytes(kerns["per-spring"].model, kerns["per-spring"])[0]
        floors.append({"n": N, "threads": {p: k.choice.describe() for p, k in kerns.items()},
                       "bytes_per_step": b64, "bytes_per_step_float32": b32,
                       "bytes_per_step_per_spring": bps,
                       "bandwidth_GBps": bw / 1e9, "floor_us": b64 / bw * 1e6,
                       "floor_float32_us": b32 / bw * 1e6, "floor_per_spring_us": bps / bw * 1e6,
                       "tissue_ratio": base / (b64 / bw),
                       "tissue_float32_ratio": med["tissue-float32"] / (b32 / bw),
                       "tissue_per_spring_ratio": med["tissue-per-spring"] / (bps / bw)})  # fmt: skip
        fl = floors[-1]
        log(f"peers N={N}: " + ", ".join(f"{k} {v * 1e6:.0f} us ({v / base:.2f}x)" for k, v in med.items())
            + f"; floor {fl['floor_us']:.0f} us at {bw / 1e9:.2f} GB/s (tissue {fl['tissue_ratio']:.2f}x floor)"
            + f"; tissue threads: {fl['threads']['float64']['mode']}")
    return {"rows": rows, "skipped": skipped, "floor": floors}
