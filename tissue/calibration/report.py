"""``tissue calibrate``: read the inputs, run :func:`calibrate`, print / plot / write the results.

The fitted scene (``--out fitted.toml``) is the input scene with the fitted
values, ``measurement`` naming the measurement file (the viewer overlays its
points) and, when the measurement carried its own rest lattice, ``data.source``
naming a JSON frame written next to it (``fitted.data.json``), so ``tissue
serve --scene fitted.toml`` and ``tissue run fitted.toml`` open it directly.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from tissue.calibration.calibrate import (
    calibrate,
    fitted_scene,
    protocol_measurement,
    stable_as_written,
)
from tissue.calibration.measurement import check_measurement, load_measurement
from tissue.errors import ParameterError
from tissue.files import atomic_output, write_file_text
from tissue.scene import Scene, resolve_scene
from tissue.studies.runner import terminal_progress
from tissue.studies.scenes import scene_rest_lattice, scene_to_toml, scene_with
from tissue.studies.sweep import write_json

__all__ = ["fitted_data_path", "main", "plot_report", "summary", "write_fitted_scene"]


def _fmt(x) -> str:
    return "undetermined" if x is None else f"{x:.6g}"


def summary(report: dict) -> str:
    """Human-readable table of a calibration report."""
    lines = [f"{'parameter':<20} {'fitted':>14} {'std. error':>14} {'initial':>12}   "
             "95 % interval"]
    for p in report["parameters"]:
        iv = p.get("interval") or {}
        span = ("undetermined" if iv.get("lo") is None else
                f"{iv['lo']:.4g} .. {'inf' if iv['hi'] is None else format(iv['hi'], '.4g')}"
                + (" (log scale)" if iv.get("scale") == "log" else ""))
        pr = p.get("profile")
        if pr is not None:
            span += ("; profile " + ("open" if pr["lo"] is None else f"{pr['lo']:.4g}") + " .. "
                     + ("open" if pr["hi"] is None else f"{pr['hi']:.4g}"))
        lines.append(f"{p['name']:<20} {p['value']:>14.8g} {_fmt(p['stderr']):>14} "
                     f"{p['initial']:>12.6g}   {span}")
    names = [p["name"] for p in report["parameters"]]
    if len(names) > 1:
        lines.append("correlation:")
        for n, row in zip(names, report["correlation"], strict=True):
            lines.append(f"  {n:<18} " + " ".join(f"{'  -  ' if c is None else f'{c:+.3f}':>7}"
                                                    for c in row))
    res = report["residual"]
    lines.append(f"residual per point ({res['units']}): RMS {res['rms']:.4g}, max {res['max']:.4g}"
                 f" over {len(res['points'])} points")
    lines.append(f"{report['solves']} solves, {report['wall_time']:.2f} s wall, "
                 f"{len(report['starts'])} start(s) ({report['runner'].get('scheduler')}), "
                 f"gradient {report['gradient']}, {report.get('scale', 'log')} scale"
                 + (f", {report['loss']['name']} loss (f_scale {report['loss']['f_scale']:g})"
                    if report.get("loss", {}).get("name", "linear") != "linear" else ""))
    lines += [f"warning: {w}" for w in report["warnings"]]
    return "\n".join(lines)


def plot_report(report: dict, path: str) -> None:
    """Measured vs fitted positions (the two coordinates of largest spread) and residuals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rest = np.asarray(report["rest"])
    axes_idx = np.argsort(np.ptp(rest, axis=0))[::-1][:2]
    names = "xyz"
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.5))
    ax.plot(rest[:, axes_idx[0]], rest[:, axes_idx[1]], "s", color="0.7", label="rest")
    for k, case in enumerate(report["cases"]):
        fit = np.asarray(case["fitted"])
        col = f"C{k % 10}"
        ax.plot(fit[:, axes_idx[0]], fit[:, axes_idx[1]], "x", color=col, ms=8,
                label=f"{case['name']} fitted")
        meas = np.array([m for m in case["measured"] if m is not None])
        ax.plot(meas[:, axes_idx[0]], meas[:, axes_idx[1]], "o", mfc="none", color=col,
                label=f"{case['name']} measured")
    ax.set_xlabel(names[axes_idx[0]])
    ax.set_ylabel(names[axes_idx[1]])
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=7)
    ax.set_title("measured (o) vs fitted (x) positions")
    pts = report["residual"]["points"]
    bx.bar(range(len(pts)), [p["residual"] for p in pts])
    bx.set_xlabel("measured point (case order)")
    bx.set_ylabel(f"|fitted - measured| ({report['residual']['units']})")
    bx.set_title(f"residuals: RMS {report['residual']['rms']:.3g}, max "
                 f"{report['residual']['max']:.3g}")
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def fitted_data_path(out: str) -> Path:
    """The JSON frame written beside ``--out FITTED.toml`` (``FITTED.data.json``) when the
    measurement carries its own rest lattice."""
    return Path(out).with_suffix(".data.json")


def write_fitted_scene(scene: Scene, report: dict, out: str, measurement_path: str,
                       own_rest: bool, log=print) -> list[str]:
    """Write the fitted scene TOML (and its rest frame when the measurement had one), with a
    step its fitted model is stable at (:func:`stable_as_written`; ``log`` says a change).

    File fields are written as absolute paths (the scene opens from anywhere); each file is
    written atomically."""
    out_p = Path(out)
    fitted = fitted_scene(scene, report, str(Path(measurement_path).resolve()))
    written = []
    if own_rest:
        data_p = fitted_data_path(out)
        shape = tuple(report["rest_shape"])
        rest = np.asarray(report["rest"]).reshape(shape + (3,))
        write_file_text(data_p, json.dumps({"frames": [rest.tolist()]}))
        written.append(str(data_p))
        fitted = scene_with(fitted, {"data.source": str(data_p.resolve()),
                                     "data.lattice": list(shape), "physics.lattice": "data"},
                            source="fitted scene")
    else:
        rest = scene_rest_lattice(fitted)
    fitted, note = stable_as_written(fitted, rest)
    if note:
        log(f"{out_p}: {note}")
    write_file_text(out_p, scene_to_toml(fitted))
    return [str(out_p)] + written


def main(measurement: str, scene: str, fit: list[str], starts: int = 1, seed: int = 0,
         scheduler: str | None = "serial", json_path: str | None = None,
         plot_path: str | None = None, out: str | None = None, gradient: str = "ift",
         scale: str = "log", loss: str = "linear", f_scale: float = 3.0,
         profile: bool = False) -> int:
    """The ``tissue calibrate`` command; returns the exit status."""
    sc = resolve_scene(scene)
    meas = load_measurement(measurement)
    check_measurement(meas, sc, source=measurement)  # refused now, not null results later
    report = calibrate(sc, meas, fit, starts=starts, seed=seed, scheduler=scheduler,
                       gradient=gradient, progress=terminal_progress("starts"), scale=scale,
                       loss=loss, f_scale=f_scale, profile=profile)
    print(summary(report))
    if json_path:
        write_json(report, json_path)
    if plot_path:
        plot_report(report, plot_path)
        print(f"plot written to {plot_path}")
    if out:
        for path in write_fitted_scene(sc, report, out, measurement, meas.rest is not None):
            print(f"wrote {path}")
    return 0


def protocol_main(scene: str, protocol: str, out: str | None, noise: float = 0.0,
                  seed: int = 0, sigma: float | None = None) -> int:
    """``tissue run SCENE --protocol P.json --out M.json``: the model's own measurement of a
    load protocol (:func:`tissue.calibration.calibrate.protocol_measurement`); exit status."""
    from tissue.data.loaders import read_json

    if not out:
        raise ParameterError("--protocol: name the measurement file to write with --out FILE")
    if not (math.isfinite(noise) and noise >= 0):
        raise ParameterError(f"--noise {noise}: expected a finite value >= 0")
    sc = resolve_scene(scene)
    meas = protocol_measurement(sc, scene_rest_lattice(sc),
                                read_json(Path(protocol), "protocol file"),
                                noise=noise, seed=seed, sigma=sigma)
    write_json(meas.model_dump(mode="json", exclude_defaults=True), out)
    return 0
