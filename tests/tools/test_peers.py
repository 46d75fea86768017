"""``tissue bench --peers`` (tissue_tools.bench.peers): every peer steps the same lattice to
the same state, the JSON rows and ratios, and the skip message without the ``bench`` extra.

Warp and Taichi are the optional extra ``bench`` (~200 MB, not in ``test``): their tests skip
with that reason when the package is missing; the NumPy and numba peers are always tested.
"""

import numpy as np
import pytest

from tissue.physics import fast
from tissue_tools.bench import peers
from tissue_tools.bench.report import peer_table

pytestmark = pytest.mark.skipif(not fast.NUMBA_AVAILABLE, reason="numba not importable")


def _final_x(name, L, steps=40):
    fn, st = peers._PEER_BUILDERS[name](L)
    for _ in range(steps):
        fn()
    x = st()[0] if callable(st) else st[0]
    return np.asarray(x.numpy() if hasattr(x, "numpy") else x)


def _reference_x(L, steps=40):
    """The peers' equations written out directly (loops over springs in NumPy)."""
    x, v = L.x.copy(), L.v.copy()
    a, b = L.pairs[:, 0], L.pairs[:, 1]
    for _ in range(steps):
        F = np.zeros_like(x)
        for s in range(L.springs):
            d = x[b[s]] - x[a[s]]
            ln = np.linalg.norm(d)
            e = d / ln
            g = L.k[s] * (ln - L.rest[s]) + L.c[s] * np.dot(v[b[s]] - v[a[s]], e)
            F[a[s]] += g * e
            F[b[s]] -= g * e
        F -= peers.PEER_KV * (x - L.x0) + (peers.PEER_CV + peers.PEER_GAMMA * L.m[:, None]) * v
        v = v + F * L.inv_m[:, None] * peers.PEER_DT
        x = x + v * peers.PEER_DT
    return x


@pytest.fixture(scope="module")
def lattice():
    return peers.peer_lattice(8)


@pytest.fixture(scope="module")
def reference(lattice):
    return _reference_x(lattice)


@pytest.mark.parametrize("name", ["numpy-bincount", "numpy-sparse", "numba-plain"])
def test_numpy_and_numba_peers_step_the_stated_equations(name, lattice, reference):
    x = _final_x(name, lattice)
    assert np.abs(reference - lattice.x).max() > 1e-4  # the lattice moved
    assert np.abs(x - reference).max() <= 1e-12 * np.abs(reference).max()


@pytest.mark.parametrize("name,module,tol", [("warp-cpu", "warp", 1e-12), ("taichi-cpu", "taichi", 1e-12),
                                             ("warp-cpu-float32", "warp", 1e-5)])  # float32 state
def test_warp_and_taichi_peers_step_the_stated_equations(name, module, tol, lattice, reference):
    pytest.importorskip(module, reason=f"{module} is the optional extra 'bench' (pip install 'tissue-sim[bench]')")
    x = _final_x(name, lattice)
    assert np.abs(x - reference).max() <= tol * np.abs(reference).max()


def test_same_spring_count_and_layout_as_the_bench_model(lattice):
    from tissue_tools.bench.common import bench_model

    model, _ = bench_model(8)
    assert lattice.springs == model.springs.count
    np.testing.assert_array_equal(lattice.pairs, model.springs.pairs)
    np.testing.assert_array_equal(lattice.rest, model.springs.rest)


def test_bench_peers_rows_ratios_and_floor():
    out = peers.bench_peers((8,), rounds=1, names=("numpy-bincount", "numba-plain"))
    rows = {r["backend"]: r for r in out["rows"]}
    assert set(rows) == {"tissue", "tissue-serial", "tissue-float32", "tissue-per-spring", "numpy-bincount",
                         "numba-plain"}
    assert rows["numba-plain"]["cpu_ratio_vs_tissue"] == pytest.approx(
        rows["numba-plain"]["cpu_us"] / rows["tissue-serial"]["cpu_us"])
    assert rows["tissue"]["ratio_vs_tissue"] == pytest.approx(1.0)
    for r in rows.values():
        assert r["median_us"] > 0 and r["springs"] == rows["tissue"]["springs"] and r["particles"] == 64
        assert r["ratio_vs_tissue"] == pytest.approx(r["median_us"] / rows["tissue"]["median_us"])
    assert rows["numpy-bincount"]["compile_s"] > 0
    (fl,) = out["floor"]
    assert fl["bytes_per_step_float32"] < fl["bytes_per_step"] and fl["bandwidth_GBps"] > 0
    assert fl["tissue_ratio"] == pytest.approx(rows["tissue"]["median_us"] / fl["floor_us"])
    # every spring its own k, c: the kernel reads them (24 B + 8 B of h for a dynamic law), not rest only
    assert fl["bytes_per_step_per_spring"] > fl["bytes_per_step"]
    assert fl["tissue_per_spring_ratio"] == pytest.approx(rows["tissue-per-spring"]["median_us"]
                                                          / fl["floor_per_spring_us"])
    assert fl["threads"]["float64"]["mode"] == "serial"  # 8 x 8: below the parallel threshold
    assert fl["threads"]["per-spring"]["mode"] == "serial"
    assert "numpy-bincount" in peer_table(out)


def test_the_per_spring_row_reads_per_spring_coefficients():
    """``tissue-per-spring``: every spring its own k and c, so no lattice block shares them;
    the ``tissue`` row's blocks all do."""
    fns, kerns = peers._project_steppers(8)
    assert "tissue-per-spring" in fns
    assert kerns["per-spring"].block_coefficients()[:, 3].max() == 0.0
    assert kerns["float64"].block_coefficients()[:, 3].min() == 1.0
    k = kerns["per-spring"].model.springs.k
    assert len(np.unique(k)) > len(k) // 2


def test_a_missing_peer_is_skipped_with_the_extra_named(monkeypatch):
    def missing(_L):
        raise ImportError("No module named 'warp'")

    monkeypatch.setitem(peers._PEER_BUILDERS, "warp-cpu", missing)
    logs = []
    fns, _c, skipped = peers.peer_steppers(peers.peer_lattice(4), ("numpy-bincount", "warp-cpu"), log=logs.append)
    assert set(fns) == {"numpy-bincount"}
    assert "tissue-sim[bench]" in skipped["warp-cpu"] and "warp-lang" in skipped["warp-cpu"]
    assert logs and "skipped" in logs[0]


def test_interactive_rows_and_the_largest_lattice():
    from tissue_tools.bench.interactive import bench_interactive, largest_interactive

    rows = bench_interactive((8, 12), frames=2)
    assert {(r["n"], r["precision"]) for r in rows} == {(8, "float64"), (8, "float32"), (12, "float64"),
                                                         (12, "float32")}
    for r in rows:
        assert r["substeps"] == 16 and r["full_ms"] > 0 and r["fps_full"] == pytest.approx(1e3 / r["full_ms"])
        assert 0 < r["cpu_ms"] < 10 * r["full_ms"]  # the thread's CPU: about the wall time alone
        assert 1 <= r["substeps_run"] <= 16 and r["speed"] <= 1.0
    fast_enough = [r["n"] for r in rows if r["precision"] == "float64" and r["fps_full"] >= 1.0]
    assert largest_interactive(rows, 1.0) == max(fast_enough)
    assert largest_interactive(rows, 1e9) is None


def test_a_refused_interactive_size_is_a_row_with_the_reason(monkeypatch):
    """The work policy may refuse a size (tissue.stepping.budget): the bench goes on with a row that
    says why, and the largest-lattice figures skip it."""
    from tissue.errors import SceneError
    from tissue_tools.bench import interactive
    from tissue_tools.bench.report import markdown_tables

    real = interactive._sim

    def sim(N, prec):
        if N == 12:
            raise SceneError("scene: physics.lattice = 12 x 12 ... over the 100 ms work budget")
        return real(N, prec)

    monkeypatch.setattr(interactive, "_sim", sim)
    rows = interactive.bench_interactive((8, 12), frames=2, precisions=("float64",), log=lambda m: None)
    assert [r["n"] for r in rows] == [8, 12] and "budget" in rows[1]["refused"]
    assert interactive.largest_interactive(rows, 1.0) == 8
    assert "| 12 | float64 | refused: scene: physics.lattice" in markdown_tables({"interactive": rows})
