"""Studies on Dask (issue 14): the task runner, tissue sweep, tissue calibrate from the CLI."""

import json
import pathlib
import subprocess
import sys

import pytest

from tissue.scene import load_scene_file
from tissue.studies.runner import run_tasks
from tissue.studies.sweep import parse_vary, sweep
from tissue_app.cli import main

ROOT = pathlib.Path(__file__).resolve().parents[2]
E2 = ROOT / "examples" / "calibration"


def test_parse_vary_includes_stop_and_reads_lists():
    assert parse_vary(["physics.structural.k=10:100:10"]) == [
        ("physics.structural.k", [10, 20, 30, 40, 50, 60, 70, 80, 90, 100])]
    assert parse_vary(["a=0.1:0.3:0.1", "b=symplectic,verlet"]) == [
        ("a", [0.1, 0.2, 0.3]), ("b", ["symplectic", "verlet"])]


def _strip_times(points):
    return [{k: v for k, v in p.items() if k != "wall_time"} for p in points]


def test_sweep_on_a_local_cluster_equals_the_serial_sweep():
    scene = load_scene_file(E2 / "e2.toml")
    vary = parse_vary(["physics.structural.k=5:15:5", "physics.integrator=symplectic,verlet"])
    serial = sweep(scene, vary, scheduler="serial", tol=1e-4, max_steps=20_000)
    local = sweep(scene, vary, scheduler=None, workers=2, tol=1e-4, max_steps=20_000)
    assert local["runner"]["scheduler"] == "local" and local["runner"]["workers"] == 2
    assert len(serial["points"]) == 6
    assert _strip_times(local["points"]) == _strip_times(serial["points"])
    assert all(p["converged"] for p in serial["points"])
    ks = [p["physics.structural.k"] for p in serial["points"]]
    assert ks == [5, 5, 10, 10, 15, 15]
    # stiffer springs: smaller displacement under the same load
    d = {p["physics.structural.k"]: p["max_displacement"] for p in serial["points"]}
    assert d[5] > d[10] > d[15]


def test_run_tasks_keeps_task_order_and_raises_task_errors():
    assert run_tasks(abs, [-3, 2, -1], scheduler="serial") == [3, 2, 1]
    with pytest.raises(TypeError):
        run_tasks(abs, ["x"], scheduler="serial")


def test_sweep_cli_writes_json_and_csv(tmp_path, capsys):
    out = tmp_path / "s.json"
    assert main(["sweep", str(E2 / "e2.toml"), "--vary", "physics.bending.k=1:2:1",
                 "--metric", "equilibrium_error,steps", "--scheduler", "serial",
                 "--tol", "1e-4", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert [p["physics.bending.k"] for p in doc["points"]] == [1, 2]
    rows = (tmp_path / "s.csv").read_text().splitlines()
    assert rows[0].startswith("physics.bending.k,equilibrium_error") and len(rows) == 3


@pytest.mark.parametrize("argv, needle", [
    (["--vary", "physics.bogus.k=1:2:1"], "physics.bogus.k"),
    (["--vary", "physics.structural.k=-1,2"], "physics.structural.k"),
    (["--vary", "physics.structural.k=3:1:1"], "STOP >= START"),
])
def test_sweep_cli_bad_vary_exits_2_naming_the_field(argv, needle, capsys):
    assert main(["sweep", str(E2 / "e2.toml"), "--scheduler", "serial", *argv]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1


def test_calibrate_cli_fits_the_e2_example_and_the_fitted_scene_runs(tmp_path, capsys):
    fitted = tmp_path / "fitted.toml"
    report = tmp_path / "r.json"
    assert main(["calibrate", str(E2 / "e2_measurement.json"), "--scene", str(E2 / "e2.toml"),
                 "--fit", "structural.k,shear.k,bending.k,virtual.creep.1",
                 "--json", str(report), "--plot", str(tmp_path / "p.png"),
                 "--out", str(fitted)]) == 0
    doc = json.loads(report.read_text())
    truth = {"structural.k": 10.0, "shear.k": 5.0, "bending.k": 2.0, "virtual.creep.1": 0.5}
    for p in doc["parameters"]:
        assert abs(p["value"] - truth[p["name"]]) <= 3 * p["stderr"], p
    assert (tmp_path / "p.png").stat().st_size > 10_000
    assert main(["run", str(fitted), "--until-equilibrium", "--tol", "1e-5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["converged"]
    sc = load_scene_file(fitted)
    assert sc.physics.structural.k == pytest.approx(doc["parameters"][0]["value"])
    assert sc.measurement and pathlib.Path(sc.measurement).is_file()


def test_calibrate_cli_bad_measurement_exits_2_naming_the_field(tmp_path, capsys):
    bad = tmp_path / "m.json"
    bad.write_text(json.dumps({"cases": [{"loads": [{"particle": 4, "force": [0, 1]}],
                                          "positions": [[0, 0, 0]] * 9}]}))
    assert main(["calibrate", str(bad), "--scene", str(E2 / "e2.toml"), "--fit",
                 "structural.k"]) == 2
    err = capsys.readouterr().err
    assert "m.json" in err and "cases[0].loads[0].force" in err


def test_library_imports_without_dask():
    code = ("import sys; sys.modules['distributed'] = None; sys.modules['dask'] = None\n"
            "import tissue.studies, tissue.calibration, tissue.studies.sweep\n"
            "from tissue.studies.runner import run_tasks, StudiesUnavailable\n"
            "assert run_tasks(abs, [-1], scheduler='serial') == [1]\n"
            "try:\n    run_tasks(abs, [-1])\nexcept StudiesUnavailable as e:\n"
            "    print(e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert "pip install 'tissue-sim[studies]'" in out


def test_a_sweep_with_nothing_to_do_says_so_and_a_loaded_scene_measures(capsys):
    """On heart (no load) every point starts at equilibrium: every metric is 0, and the
    sweep says why (stderr and the JSON's warnings). heart-loaded (the README's example)
    measures a displacement that falls with the stiffness."""
    from tissue.scene import resolve_scene

    assert main(["sweep", "heart", "--vary", "physics.structural.k=10,20",
                 "--scheduler", "serial", "--json", "-"]) == 0
    captured = capsys.readouterr()
    assert "nothing to do" in captured.err and "heart-loaded" in captured.err
    doc = json.loads(captured.out[captured.out.index("{"):])
    assert any("nothing to do" in w for w in doc["warnings"])
    loaded = sweep(resolve_scene("heart-loaded"), parse_vary(["physics.structural.k=10,40"]),
                   scheduler="serial")
    assert "warnings" not in loaded and all(p["steps"] > 0 for p in loaded["points"])
    d = [p["max_displacement"] for p in loaded["points"]]
    assert d[0] > d[1] > 0.0, d
