"""The closing figures of issue 14 (calibration and studies), on the E2 example.

    python scripts/calibration_figures.py [--trials 50] [--json docs/calibration_figures.json]

1. noise-free recovery (3 load cases, 2..5 parameters): fitted vs true
2. 0.05 mm Gaussian noise, sigma given: standard-error coverage over seeded trials, and the
   coverage of the reported 95 % intervals (log scale) against symmetric +-1.96 SE ones
3. IFT vs finite-difference gradients: Jacobian time and whole-fit wall time / solves
4. a sweep serial vs on an embedded LocalCluster (2 workers), including its start
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from tissue.calibration.calibrate import calibrate, synthetic_measurement
from tissue.calibration.parameters import parse_fit
from tissue.calibration.problem import Problem
from tissue.scene import load_scene_file
from tissue.studies.scenes import scene_rest_lattice, scene_with
from tissue.studies.sweep import parse_vary, sweep

ROOT = Path(__file__).resolve().parent.parent
TRUTH = {"structural.k": 10.0, "shear.k": 5.0, "bending.k": 2.0, "virtual.creep.1": 0.5,
         "virtual.creep.0": 1.0}
CASES = [[(4, (0.0, 10.0, 20.0))], [(1, (0.0, -10.0, 10.0))], [(5, (10.0, 0.0, 5.0))]]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    guess = load_scene_file(ROOT / "examples" / "calibration" / "e2.toml")
    rest = scene_rest_lattice(guess)
    out: dict = {}
    # 1. exact recovery
    rows = []
    for k in (2, 3, 4, 5):
        names = list(TRUTH)[:k]
        truth = scene_with(guess, {f"physics.{n}": TRUTH[n] for n in names})
        rep = calibrate(guess, synthetic_measurement(truth, rest, CASES), names)
        for p in rep["parameters"]:
            rows.append({"k": k, "name": p["name"], "true": TRUTH[p["name"]],
                         "fitted": p["value"],
                         "rel_error": abs(p["value"] - TRUTH[p["name"]]) / TRUTH[p["name"]]})
        print(f"{k} parameters: max rel error "
              f"{max(r['rel_error'] for r in rows if r['k'] == k):.2e}, "
              f"{rep['solves']} solves, {rep['wall_time']:.2f} s")
    out["exact"] = rows
    # 2. coverage
    names = list(TRUTH)[:4]
    truth = scene_with(guess, {f"physics.{n}": TRUTH[n] for n in names})
    inside = {n: 0 for n in names}
    in95 = {n: {"log": 0, "symmetric": 0} for n in names}
    joint, fits, ses = 0, [], []
    t0 = time.perf_counter()
    for seed in range(args.trials):
        meas = synthetic_measurement(truth, rest, CASES, noise=0.05, seed=seed, sigma=0.05)
        rep = calibrate(guess, meas, names)
        ok = {p["name"]: abs(p["value"] - TRUTH[p["name"]]) <= 3 * p["stderr"]
              for p in rep["parameters"]}
        for n in names:
            inside[n] += ok[n]
        for p in rep["parameters"]:
            t, iv = TRUTH[p["name"]], p["interval"]
            in95[p["name"]]["log"] += iv["lo"] <= t <= (iv["hi"] if iv["hi"] is not None
                                                        else np.inf)
            in95[p["name"]]["symmetric"] += abs(p["value"] - t) <= 1.96 * p["stderr"]
        joint += all(ok.values())
        fits.append([p["value"] for p in rep["parameters"]])
        ses.append([p["stderr"] for p in rep["parameters"]])
    fits, ses = np.array(fits), np.array(ses)
    out["coverage"] = {"trials": args.trials, "joint": joint / args.trials,
                       "per_parameter": {n: inside[n] / args.trials for n in names},
                       "interval95": {n: {k: v / args.trials for k, v in in95[n].items()}
                                      for n in names},
                       "mean_fitted": dict(zip(names, fits.mean(0).tolist(), strict=True)),
                       "sd_fitted": dict(zip(names, fits.std(0, ddof=1).tolist(), strict=True)),
                       "mean_stderr": dict(zip(names, ses.mean(0).tolist(), strict=True)),
                       "wall_s": time.perf_counter() - t0}
    print("coverage", json.dumps(out["coverage"], indent=1))
    # 3. IFT vs FD, on E2 (3 x 3) and on its patch sampled as a 12 x 12 physics lattice
    big = scene_with(guess, {"physics.lattice": [12, 12], "physics.integrator": "implicit",
                             "physics.dt": 0.05,
                             "loads": [{"particle": 66, "force": [0.0, 10.0, 20.0]}]})
    big_cases = [[(66, (0.0, 10.0, 20.0))], [(30, (0.0, -10.0, 10.0))],
                 [(100, (10.0, 0.0, 5.0))]]
    out["gradient"] = {}
    for label, sc, cases in (("3x3", guess, CASES), ("12x12", big, big_cases)):
        tr = scene_with(sc, {f"physics.{n}": TRUTH[n] for n in names})
        meas = synthetic_measurement(tr, scene_rest_lattice(sc), cases, noise=0.05, seed=0,
                                     sigma=0.05)
        grad = {}
        for mode in ("ift", "fd"):
            prob = Problem(sc, meas, parse_fit(names), gradient=mode)
            p = prob.initial()
            times = []
            for _ in range(5):
                prob._last = None  # noqa: SLF001 - time the Jacobian after a fresh solve
                prob.residuals(p)
                s0 = prob.solves
                t = time.perf_counter()
                prob.jacobian(p)
                times.append(time.perf_counter() - t)
            rep = calibrate(sc, meas, names, gradient=mode)
            grad[mode] = {"jacobian_s": float(np.median(times)),
                          "jacobian_solves": prob.solves - s0, "fit_wall_s": rep["wall_time"],
                          "fit_solves": rep["solves"]}
        grad["speedup_jacobian"] = grad["fd"]["jacobian_s"] / grad["ift"]["jacobian_s"]
        grad["speedup_fit"] = grad["fd"]["fit_wall_s"] / grad["ift"]["fit_wall_s"]
        out["gradient"][label] = grad
    print("gradient", json.dumps(out["gradient"], indent=1))
    # 4. sweeps serial vs LocalCluster (2 workers): tiny 3 x 3 points, then 12 x 12 implicit
    out["sweep"] = {}
    for label, sc, spec in (
            ("3x3", guess, ["physics.structural.k=2:40:2",
                            "physics.integrator=symplectic,verlet"]),
            ("12x12", big, ["physics.structural.k=2:40:2", "physics.shear.k=5,10"])):
        sw = {}
        sweep(sc, parse_vary([spec[0].split("=")[0] + "=2:2:1"]), scheduler="serial")  # JIT
        for sched in ("serial", None):
            res = sweep(sc, parse_vary(spec), scheduler=sched, workers=2, tol=1e-6,
                        max_steps=100_000)
            sw["serial" if sched else "local"] = {"points": len(res["points"]),
                                                  "total_s": res["wall_time"], **res["runner"]}
        out["sweep"][label] = sw
    print("sweep", json.dumps(out["sweep"], indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, allow_nan=False))


if __name__ == "__main__":
    main()
