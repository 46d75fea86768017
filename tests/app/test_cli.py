"""The `tissue` command line, run as a user runs it (subprocess)."""

import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest


def tissue(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "tissue_app.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_help_lists_the_commands():
    out = tissue("--help")
    assert out.returncode == 0
    for cmd in ("serve", "screenshot", "scenes", "run", "export", "experiment", "bench"):
        assert cmd in out.stdout


def test_scenes_json():
    out = tissue("scenes", "--json")
    assert out.returncode == 0
    names = [row["name"] for row in json.loads(out.stdout)]
    assert "heart" in names


def test_run_steps_json():
    out = tissue("run", "heart", "--steps", "50", "--json")
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["steps"] == 50 and res["scene"] == "heart" and len(res["positions"]) == 256


def test_export_writes_a_loadable_file(tmp_path):
    import trimesh

    path = tmp_path / "heart.glb"
    out = tissue("export", "heart", "--out", str(path))
    assert out.returncode == 0, out.stderr
    mesh = trimesh.load(path, force="mesh")
    assert len(mesh.vertices) == 64 * 64


# (an unknown scene, an unknown experiment and an unknown export format are cases of
# tests/reliability/test_user_errors.py, with these needles among theirs)
@pytest.mark.parametrize("args,needle", [
    (("serve", "--headless", "--max-sessions", "0"), "--max-sessions 0: expected 1..1000"),
    (("serve", "--headless", "--idle-minutes", "-1"), "--idle-minutes -1.0"),
    (("serve", "--headless", "--mode", "lecture"), "invalid choice: 'lecture'"),
    (("serve", "--headless", "--mode", "class"), "--mode class needs --token"),
    (("load", "--mode", "private", "--clients", "0"), "--clients 0: expected 1..200"),
])
def test_user_errors_exit_2_without_traceback(args, needle):
    out = tissue(*args)
    assert out.returncode == 2
    assert needle in out.stderr
    assert "Traceback" not in out.stderr


# ----------------------------------------------------------------- issue 12: output and errors
def test_experiment_without_json_prints_a_claim_table():
    out = tissue("experiment", "E1")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].startswith("E1:") and "measured" in lines[1] and "claim" in lines[1]
    assert sum(line.rstrip().endswith("holds") for line in lines) == 2
    assert not out.stdout.lstrip().startswith("{")  # not the JSON object
    js = tissue("experiment", "E1", "--json")
    assert json.loads(js.stdout)["claim_holds"] is True


@pytest.mark.parametrize("name", ["E1", "E2", "E3", "E4", "E5", "E6", "E7"])
def test_every_experiment_has_a_summary(name):
    from tissue.experiments import load_experiment

    assert callable(getattr(load_experiment(name), "summary", None))


@pytest.mark.parametrize("args", [("run", "heart", "--steps", "1", "--json"),
                                  ("scenes",), ("--help",)])
def test_a_pipe_closed_early_prints_no_traceback(args):
    proc = subprocess.Popen([sys.executable, "-m", "tissue_app.cli", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader went away before anything was written (`| true`)
    err = proc.stderr.read().decode()
    proc.wait(timeout=120)
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
    assert proc.returncode in (0, 141)


def _small_loaded_scene(tmp_path):
    path = tmp_path / "small.toml"
    path.write_text('name = "small"\n[physics]\nlattice = [4, 4]\nintegrator = "symplectic"\n'
                    '[[loads]]\nparticle = 5\nforce = [0.0, 0.0, 0.5]\n')
    return str(path)


def _json_runs(*argvs) -> list[dict]:
    """``tissue ARGV --json`` for each argv, two at a time (independent processes)."""
    with ThreadPoolExecutor(max_workers=2) as pool:
        return [json.loads(out.stdout)
                for out in pool.map(lambda argv: tissue(*argv, "--json"), argvs)]


def test_until_equilibrium_counts_real_steps(tmp_path):
    scene = _small_loaded_scene(tmp_path)
    rest, res = _json_runs(("run", "heart", "--until-equilibrium", "--tol", "1e-3"),
                           ("run", scene, "--until-equilibrium", "--tol", "1e-3"))
    assert rest["converged"] and rest["steps"] == 0  # the heart starts at rest
    n = res["steps"]
    assert res["converged"] and n > 0 and n % 1000 != 0
    before, at = _json_runs(("run", scene, "--steps", str(n - 1)),
                            ("run", scene, "--steps", str(n)))
    assert max(before["residual"], before["max_speed"]) >= 1e-3  # not yet at rest one step before
    assert at["positions"] == res["positions"]


def test_a_run_that_does_not_reach_equilibrium_exits_1(tmp_path):
    """--until-equilibrium that stops at --max-steps short of it exits 1 and says so (the
    JSON is still printed, converged false). Before, it exited 0."""
    out = tissue("run", _small_loaded_scene(tmp_path), "--until-equilibrium", "--max-steps", "5",
                 "--json")
    assert out.returncode == 1, (out.returncode, out.stderr)
    assert json.loads(out.stdout)["converged"] is False
    assert "not at equilibrium after 5 steps" in out.stderr and "--max-steps" in out.stderr


def test_unknown_scene_key_suggests_the_closest(tmp_path):
    path = tmp_path / "typo.toml"
    path.write_text('name = "x"\n[physics.strucural]\nk = 3\n[interaction]\nradiuss = 1.0\n')
    out = tissue("run", str(path), "--steps", "1")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "physics.strucural: unknown key (did you mean 'structural'?)" in out.stderr
    assert "interaction.radiuss: unknown key (did you mean 'radius'?)" in out.stderr


def test_range_error_names_the_field_not_a_table(tmp_path):
    path = tmp_path / "range.toml"
    path.write_text('name = "x"\n[physics]\ndt = 5.0\n[[loads]]\nparticle = 999\n'
                    'force = [0.0, 0.0, 1.0]\n')
    out = tissue("run", str(path), "--steps", "1")
    assert out.returncode == 2
    assert "physics.dt = 5.0: Input should be less than or equal to 1" in out.stderr
    path.write_text('name = "x"\n[[loads]]\nparticle = 999\nforce = [0.0, 0.0, 1.0]\n')
    out = tissue("run", str(path), "--steps", "1")
    assert "loads[0].particle = 999 is out of range" in out.stderr
    assert "{" not in out.stderr  # no dict repr of the scene


@pytest.mark.parametrize(("args", "unknown", "near"), [
    (("run", "heart", "--stpes", "10"), "--stpes", "--steps"),
    (("screenshot", "--output", "x.png"), "--output", "--out"),
    (("serve", "--tokn", "x" * 16), "--tokn", "--token"),
])
def test_a_misspelled_option_is_named_with_the_nearest(args, unknown, near):
    """Named before argparse's complaint about a required option the user did give."""
    out = tissue(*args)
    assert out.returncode == 2
    last = out.stderr.strip().splitlines()[-1]
    assert f"unknown option {unknown} (did you mean {near}?)" in last, out.stderr
    assert "required" not in out.stderr


def test_an_abbreviated_option_still_works():
    out = tissue("run", "heart", "--step", "3", "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["steps"] == 3


def test_a_run_with_nothing_to_do_says_so():
    out = tissue("run", "heart", "--until-equilibrium", "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["steps"] == 0
    assert "nothing to do" in out.stderr and "[[loads]]" in out.stderr


def test_an_experiment_reruns_with_a_fitted_scenes_coefficients(tmp_path):
    """`tissue experiment E2 --physics fitted.toml`: E2's own points, corners and step, the
    fitted scene's coefficients (a stiffer structural k moves point 5 less)."""
    from tissue.scene import load_scene_file
    from tissue.studies.scenes import scene_to_toml, scene_with

    e2 = load_scene_file("examples/calibration/e2.toml")
    stiff = tmp_path / "stiff.toml"
    stiff.write_text(scene_to_toml(scene_with(e2, {"physics.structural.k": 40.0})))
    base = json.loads(tissue("experiment", "E2", "--json").stdout)
    out = tissue("experiment", "E2", "--physics", str(stiff), "--json")
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert got["loaded_displacement_norm"] < 0.95 * base["loaded_displacement_norm"], (got, base)
    assert got["recovered_max_error"] < 1e-3 and len(got["initial"]) == 9
    text = tissue("experiment", "E2", "--physics", str(stiff))
    assert text.stdout.startswith(f"coefficients from {stiff}: structural.k 40,")
    refused = tissue("experiment", "E1", "--physics", str(stiff))
    assert refused.returncode == 2 and "e1.toml: this experiment has no [physics] table" in \
        refused.stderr


def test_run_a_protocol_writes_a_measurement_that_calibrates(tmp_path):
    """`tissue run E2 --protocol P --out M`: load 2 s, release 3 s; the file it writes is a
    measurement `tissue calibrate` fits back to E2's creep coefficient."""
    protocol = tmp_path / "release.json"
    protocol.write_text(json.dumps({
        "phases": [{"loads": [{"particle": 4, "force": [0, 10, 20]}], "duration": 2.0},
                   {"duration": 3.0}],
        "times": [0.25 * k for k in range(1, 21)]}))
    meas = tmp_path / "m.json"
    out = tissue("run", "E2", "--protocol", str(protocol), "--out", str(meas), "--noise", "0.002",
                 "--sigma", "0.002")
    assert out.returncode == 0, out.stderr
    data = json.loads(meas.read_text())
    series = data["series"][0]
    assert len(series["positions"]) == 20 and series["positions"][0][0] is None  # corner fixed
    x4 = [row[4] for row in series["positions"]]
    rest4 = data["rest"][1][1]
    moved = [sum((a - b) ** 2 for a, b in zip(p, rest4, strict=True)) ** 0.5 for p in x4]
    assert moved[7] > 1.0 and moved[-1] < 0.3 * moved[7], moved  # loaded, then recovering
    fit = tissue("calibrate", str(meas), "--scene", "E2", "--fit", "virtual.creep.0=0.1:10",
                 "--json", "-")
    assert fit.returncode == 0, fit.stderr
    got = json.loads(fit.stdout[fit.stdout.index("{"):])["parameters"][0]
    assert got["interval"]["lo"] < 1.0 < got["interval"]["hi"], got
    same = tissue("run", "E2", "--protocol", str(meas), "--out", str(meas))
    assert same.returncode == 2 and "would overwrite the protocol" in same.stderr
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"phases": [{"duration": 1.0}], "times": [0.5, 2.0]}))
    refused = tissue("run", "E2", "--protocol", str(bad), "--out", str(tmp_path / "x.json"))
    assert refused.returncode == 2 and "after the protocol's end at 1 s" in refused.stderr
    bad.write_text(json.dumps({"phases": [{"duration": 1.0}], "times": [0.5],
                               "measured": [[4]]}))
    refused = tissue("run", "E2", "--protocol", str(bad), "--out", str(tmp_path / "x.json"))
    assert refused.returncode == 2 and "measured = [[4]]: expected a list of particle" in \
        refused.stderr, refused.stderr
