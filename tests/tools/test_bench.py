"""``tissue bench --quick``-style smoke test: the JSON structure (no timing assertions).

Uses an even smaller internal size list (8, 12), one accuracy level and a smaller memory
bandwidth probe (64 MiB, 3 rounds instead of 256 MiB, 7: first-touching 512 MiB took 7 s
here; the report's ``*_256MiB_*`` figures are then 64 MiB ones, which nothing here reads)
and 3 floor rounds instead of 15, to stay well under 60 s.
"""

import json

import numpy as np
import pytest

import tissue_tools.bench as bench
import tissue_tools.bench.autostep as bench_autostep
import tissue_tools.bench.common as bench_common
import tissue_tools.bench.kernel as bench_kernel


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bench")
    mp = pytest.MonkeyPatch()
    mp.setattr(bench, "QUICK_SIZES", (8, 12))
    mp.setattr(bench_autostep, "AUTOSTEP_LEVELS", ("balanced",))
    for name in ("measure_bandwidth", "measure_read_bandwidth"):
        real = getattr(bench_common, name)
        mp.setattr(bench_kernel, name, lambda real=real: real(mib=64, rounds=3))
    real_floor = bench_kernel.bench_floor
    mp.setattr(bench, "bench_floor", lambda N, rows, rounds, log: real_floor(N, rows, 3, log))
    try:
        code = bench.main(quick=True, json_path=str(tmp / "bench.json"), plot_dir=str(tmp / "plots"))
    finally:
        mp.undo()
    data = json.loads((tmp / "bench.json").read_text())
    return code, data, tmp


def test_exit_code_and_plots(result):
    code, _, tmp = result
    assert code == 0
    for name in ("bench_speed.png", "bench_frame.png"):
        p = tmp / "plots" / name
        assert p.exists() and p.stat().st_size > 10_000


def test_explicit_rows(result):
    _, data, _ = result
    rows = data["explicit"]
    assert {r["n"] for r in rows} == {8, 12}
    backends = {r["backend"] for r in rows}
    assert {"numpy", "numba", "numba-pairs"} <= backends
    for r in rows:
        assert set(r) >= {"n", "backend", "median_us", "springs", "particles", "speedup", "ns_per_spring"}
        assert r["median_us"] > 0 and r["springs"] > 0 and r["particles"] == r["n"] ** 2
    numpy_rows = [r for r in rows if r["backend"] == "numpy"]
    assert all(r["speedup"] == pytest.approx(1.0) for r in numpy_rows)


def test_floor(result):
    _, data, _ = result
    fl = data["floor"]
    assert fl["n"] == 12 and fl["bandwidth_GBps"] > 0 and fl["bytes_per_step"] > 0
    assert fl["floor_us"] == pytest.approx(fl["bytes_per_step"] / (fl["bandwidth_GBps"] * 1e9) * 1e6, rel=1e-2)
    assert "GB/s" in fl["arithmetic"] and fl["ratio"] > 0 and fl["ratio_cold"] > 0
    # the lattice kernel reads no index pairs, and the bench model's families share one k, c, h
    # each (read once per block): 8 B (rest) per spring + 179 B per particle
    assert fl["springs_with_pairs"] == 0 and fl["springs_with_law"] == 0
    assert fl["springs_shared"] == fl["springs"] and "8 B (rest)" in fl["arithmetic"]
    assert fl["bytes_per_step"] == fl["springs"] * 8 + fl["particles"] * 179


def test_floor_bytes_follow_the_kernels_reads():
    """Per-spring coefficients cost their 24 B (+ 8 B of h for a dynamic law), index pairs 8 B
    more, the float32 path half the spring bytes."""
    from tissue.physics import fast
    from tissue_tools.bench.common import bench_model
    from tissue_tools.bench.kernel import _explicit_floor_bytes

    def floor(model, kernel=None):  # (bytes, springs read with their index pairs)
        nbytes, terms = _explicit_floor_bytes(model, kernel)
        return nbytes, terms["paired"]

    model, _state = bench_model(8)
    S, n = model.springs.count, model.n
    dynamic = int((model.springs.law_code == 1).sum())
    assert 0 < dynamic < S
    assert floor(model) == (S * 24 + dynamic * 8 + S * 8 + n * 179, S)  # no kernel: pairs
    kern = fast.FastKernel(model)
    assert floor(model, kern) == (S * 8 + n * 179, 0)
    assert floor(model, fast.FastKernel(model, precision="float32")) == (S * 4 + n * 179, 0)
    sl = model.families["structural"]
    model.set_family_values("structural", k=np.linspace(9.0, 11.0, sl.stop - sl.start))
    assert floor(model, kern) == ((S - dynamic) * 8 + dynamic * 32 + n * 179, 0)


def test_other_parts(result):
    _, data, _ = result
    assert {r["backend"] for r in data["implicit"]} >= {"numpy", "numba"}
    assert all(r["cg_iterations"] >= 1 for r in data["implicit"])
    geo = data["geometry"]
    assert {r["data"] for r in geo} == {"3x3", "4x4", "8x8"}
    assert {r["method"] for r in geo} == {"naive", "operator", "W-product"}
    disp = data["display"]
    assert {(r["state"], r["method"]) for r in disp} == {(s, m) for s in ("rest", "folding")
                                                          for m in ("numpy", "compiled")}
    assert all(r["median_us"] > 0 for r in disp)
    phases = {(r["phase"], r["backend"]) for r in data["frame"]}
    for ph in ("drag", "substeps", "surface", "payload", "frame_total", "fps"):
        assert (ph, "numba") in phases and (ph, "numpy") in phases
    st = {r["backend"]: r for r in data["startup"]}
    assert set(st) == {"numba", "numpy"} and all(r["first_frame_s"] > 0 for r in st.values())
    cases = {r["case"] for r in data["scene_cost"]}
    assert {"structural only", "all families, virtual off", "frame at rest", "surface only"} <= cases
    rest = next(r for r in data["scene_cost"] if r["case"] == "frame at rest")
    assert rest["physics_active"] is False  # a scene at rest does not step the physics
    auto = data["autostep"]
    assert [r["accuracy"] for r in auto] == ["balanced"]
    a = auto[0]
    assert a["auto_integrator"] in ("symplectic", "verlet", "implicit") and a["auto_substeps"] >= 1
    assert a["auto_meets"] is True and "cost_ratio" in a and a["hand"]
    assert set(data["part_seconds"]) >= {"explicit", "floor", "implicit", "geometry", "display",
                                         "frame", "substep_batch", "startup", "scene_cost",
                                         "autostep"}
    batch = data["substep_batch"]
    assert {(r["n"], r["mode"]) for r in batch} == {(n, mode) for n in (16, 32)
                                                   for mode in ("batch", "stages", "each")}
    assert all(r["same_state"] and r["median_us"] > 0 for r in batch)


def test_step_cost_rows_beside_the_policy_table(result):
    from tissue.stepping.budget import cost_ns

    _, data, _ = result
    rows = data["step_cost"]
    assert {(r["n"], r["integrator"]) for r in rows} == {
        (n, i) for n in (16, 32) for i in ("symplectic", "explicit", "verlet", "implicit")}
    for r in rows:
        assert 0 < r["min_ns"] <= r["median_ns"] and r["table_ns"] == cost_ns(r["integrator"], r["n"] ** 2)


def test_the_pointer_bench_runs_both_conditions_side_by_side(capsys):
    """``python -m tissue_tools.bench.pointer``: alternating blocks, each computing frames at
    the loop's rate, and a ratio of the two medians (its value is the machine's to say)."""
    from tissue_tools.bench import pointer

    assert pointer.main(["--rounds", "2", "--seconds", "1", "--hz", "60"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["command"] == "python -m tissue_tools.bench.pointer"
    assert [r["wake"] for r in out["rows"]] == [True, False, False, True]
    assert all(r["fps"] > 10 and r["cpu_ms_per_frame"] > 0 for r in out["rows"]), out["rows"]
    assert out["no_wake_over_wake"] == pytest.approx(
        out["no_wake_ms_per_frame"] / out["wake_ms_per_frame"], rel=1e-3)


def test_the_gil_bench_shows_what_releasing_the_gil_costs_a_tiny_kernel(capsys):
    """``python -m tissue_tools.bench.gil``: the shipped read-out kernel (GIL held) and the
    same code releasing the GIL, side by side, alone and beside two busy Python threads."""
    from tissue_tools.bench import gil

    assert gil.main(["--rounds", "2", "--seconds", "0.4", "--busy", "2"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["command"] == "python -m tissue_tools.bench.gil"
    assert {(r["variant"], r["busy"]) for r in out["rows"]} == {
        (v, b) for v in ("held", "released") for b in (0, 2)}
    assert all(r["frames"] > 0 and 0 < r["median_ms"] <= r["p95_ms"] for r in out["rows"])
    # beside busy threads a call that lets the GIL go waits for it to come back: the two
    # variants' own medians in this run are the baseline (measured: ~260x)
    assert out["summary"]["2"]["released_over_held"] > 3, out["summary"]


def test_the_grab_bench_times_both_solvers_and_they_agree(capsys):
    """``python -m tissue_tools.bench.grab``: a grab's drag setting with the banded Cholesky
    (shipped) and the banded LU, side by side, at rest and pulled; the same stiffness."""
    from tissue_tools.bench import grab

    assert grab.main(["--rounds", "2"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["command"] == "python -m tissue_tools.bench.grab"
    rows = {(r["state"], r["solver"]): r for r in out["rows"]}
    assert set(rows) == {(s, v) for s in ("rest", "pulled") for v in ("cholesky", "lu")}
    for state in ("rest", "pulled"):
        a, b = rows[(state, "cholesky")], rows[(state, "lu")]
        assert a["stiffness"] == pytest.approx(b["stiffness"], rel=1e-9) and a["stiffness"] > 0
        assert a["ms"] > 0 and b["ms"] > 0
        assert out["lu_over_cholesky_cpu"][state] == pytest.approx(b["cpu_ms"] / a["cpu_ms"], rel=0.01)
    assert rows[("rest", "cholesky")]["stiffness"] != rows[("pulled", "cholesky")]["stiffness"]
