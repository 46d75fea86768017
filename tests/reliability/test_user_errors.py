"""Issue 6.1: user errors. Every ``tissue`` command exits 2 with a message naming the file,
the field / line, the value and what was expected, and never a traceback. A bad scene
sent through the API is refused with 422 and the current scene keeps running.

The commands run as a user runs them (subprocesses, all cases at once in a small pool to
keep the suite short); each case is still its own test.
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from .conftest import make_api, tissue, wait_for

GOOD_SCENE = 'name = "mini"\n[data]\nsource = "{src}"\n[physics]\nlattice = "data"\n'


def _files(d):
    """Write the bad (and a few good) input files; returns {key: path}."""
    f = {}

    def w(name, text, binary=False):
        p = d / name
        p.write_bytes(text) if binary else p.write_text(text)
        f[name] = str(p)

    w("bad_toml.toml", 'name = "x"\n[physics\ndt = 1\n')
    w("bad_type.toml", 'name = "x"\n[physics]\ndt = "fast"\n')
    w("unknown_key.toml", 'name = "x"\nbogus = 1\n')
    w("typo_table.toml", 'name = "x"\n[physic]\ndt = 0.001\n')
    w("range.toml", 'name = "x"\n[physics]\nsubsteps = 0\n')
    w("nan_dt.toml", 'name = "x"\n[physics]\ndt = nan\n')
    w("huge_lattice.toml", 'name = "x"\n[physics]\nlattice = [100000, 2]\n')
    w("bad_load.toml", 'name = "x"\n[physics]\nlattice = [4, 4]\n[[loads]]\nparticle = 99\n'
                       'force = [0, 0, 1]\n')
    w("bad_name.toml", 'name = "has space/slash"\n')
    w("missing_data.toml", 'name = "x"\n[data]\nsource = "no_such_frames.csv"\n')
    w("missing_base.toml", 'name = "x"\n[geometry.base_surface]\nsource = "no_such_base.npy"\n')
    w("not_utf8.toml", b'name = "\xff\xfe"\n', binary=True)
    w("nan.csv", "frame,i,j,x,y,z\n0,0,0,1,2,3\n0,0,1,1,2,nan\n")
    w("word.csv", "frame,i,j,x,y,z\n0,0,0,1,2,3\n0,0,1,1,two,3\n")
    w("no_z.csv", "frame,i,j,x,y\n0,0,0,1,2\n")
    w("holes.csv", "frame,i,j,x,y,z\n0,0,0,0,0,0\n0,0,1,0,1,0\n0,1,0,1,0,0\n")
    w("garbage.npy", b"this is not an npy file", binary=True)
    np.save(d / "wrong_shape.npy", np.zeros((4, 4)))
    f["wrong_shape.npy"] = str(d / "wrong_shape.npy")
    w("ragged.json", '{"frames": [[[[0,0,0],[0,1,0]],[[1,0,0]]]]}')
    w("broken.json", '{"frames": [[[0,0,0]')
    (d / "dir.toml").mkdir()
    f["dir.toml"] = str(d / "dir.toml")
    return f


def _cases(f, tmp):
    """(id, argv, needles that must all appear in stderr)."""
    return [
        ("scene-missing", ["run", str(tmp / "nope.toml"), "--steps", "1"],
         ["nope.toml", "not found"]),
        ("scene-unknown-name", ["run", "nope", "--steps", "1"], ["unknown scene 'nope'", "heart"]),
        ("toml-syntax", ["run", f["bad_toml.toml"], "--steps", "1"],
         ["bad_toml.toml", "not valid TOML", "line 2"]),
        ("field-type", ["run", f["bad_type.toml"], "--steps", "1"],
         ["bad_type.toml", "physics.dt", "'fast'", "valid number"]),
        ("field-unknown", ["run", f["unknown_key.toml"], "--steps", "1"],
         ["unknown_key.toml", "bogus", "unknown key"]),
        ("field-range", ["run", f["range.toml"], "--steps", "1"],
         ["range.toml", "physics.substeps", "= 0", "greater than or equal to 1"]),
        ("field-nan", ["run", f["nan_dt.toml"], "--steps", "1"], ["physics.dt", "nan"]),
        ("lattice-limit", ["run", f["huge_lattice.toml"], "--steps", "1"],
         ["physics.lattice", "100000", "less than or equal to 256"]),
        ("load-index", ["run", f["bad_load.toml"], "--steps", "1"],
         ["loads[0].particle = 99", "out of range", "0..15"]),
        ("scene-name", ["run", f["bad_name.toml"], "--steps", "1"], ["name", "letters, digits"]),
        ("data-file-missing", ["run", f["missing_data.toml"], "--steps", "1"],
         ["no_such_frames.csv", "not found"]),
        ("base-file-missing", ["run", f["missing_base.toml"], "--steps", "1"],
         ["no_such_base.npy", "not found"]),
        ("scene-not-utf8", ["run", f["not_utf8.toml"], "--steps", "1"],
         ["not_utf8.toml", "cannot read scene file"]),
        ("scene-is-dir", ["run", f["dir.toml"], "--steps", "1"], ["dir.toml", "cannot read"]),
        ("csv-nan", ["run", f["nan.csv"], "--steps", "1"],
         ["nan.csv", "line 3", "column z", "'nan'", "finite"]),
        ("csv-word", ["run", f["word.csv"], "--steps", "1"], ["word.csv", "line 3", "'two'"]),
        ("csv-incomplete", ["run", f["holes.csv"], "--steps", "1"], ["holes.csv", "missing"]),
        ("npy-garbage", ["run", f["garbage.npy"], "--steps", "1"],
         ["garbage.npy", "not a readable NPY file"]),
        ("npy-shape", ["run", f["wrong_shape.npy"], "--steps", "1"],
         ["wrong_shape.npy", "(4, 4)", "expected (frames, m, n, 3)"]),
        ("json-ragged", ["run", f["ragged.json"], "--steps", "1"], ["ragged.json"]),
        ("json-syntax", ["run", f["broken.json"], "--steps", "1"], ["broken.json", "JSON"]),
        ("experiment-name", ["experiment", "E99"], ["unknown experiment 'E99'", "E1"]),
        ("steps-negative", ["run", "heart", "--steps", "-5"], ["--steps -5", ">= 0"]),
        ("steps-word", ["run", "heart", "--steps", "abc"], ["--steps", "invalid int value: 'abc'"]),
        ("max-steps", ["run", "heart", "--until-equilibrium", "--max-steps", "-3"],
         ["--max-steps -3", ">= 1"]),
        ("tol-nan", ["run", "heart", "--until-equilibrium", "--tol", "nan"],
         ["--tol nan", "positive"]),
        ("export-format", ["export", "heart", "--out", str(tmp / "x.xyz")],
         ["x.xyz", "unknown format '.xyz'", ".glb"]),
        ("export-dir", ["export", "heart", "--out", str(tmp / "no" / "x.glb")],
         ["does not exist"]),
        ("export-frame", ["export", "heart", "--out", str(tmp / "x.glb"), "--frame", "99999"],
         ["frame 99999", "0..799"]),
        ("screenshot-width", ["screenshot", "--out", str(tmp / "s.png"), "--width", "-5"],
         ["--width -5", "64..4096"]),
        ("screenshot-height", ["screenshot", "--out", str(tmp / "s.png"), "--height", "0"],
         ["--height 0", "64..4096"]),
        ("screenshot-view", ["screenshot", "--out", str(tmp / "s.png"), "--view", "under"],
         ["invalid choice: 'under'"]),
        ("serve-port-negative", ["serve", "--headless", "--port", "-1"],
         ["--port -1", "1..65535"]),
        ("serve-api-port", ["serve", "--headless", "--api-port", "99999"], ["--api-port 99999"]),
        ("serve-host-unbindable", ["serve", "--headless", "--host", "10.255.255.1", "--token",
                                   "t" * 16], ["10.255.255.1", "cannot bind"]),
        ("serve-data-dir", ["serve", "--headless", "--data-dir", str(tmp / "nodir")],
         ["--data-dir", "not a directory"]),
        ("serve-scene", ["serve", "--headless", "--scene", f["bad_type.toml"]],
         ["physics.dt", "'fast'"]),
        ("load-clients", ["load", "--clients", "0"], ["--clients 0", "1..100"]),
        ("soak-tol", ["soak", "--tol", "-1"], ["--tol", "positive"]),
        ("soak-json-dir", ["soak", "--json", str(tmp / "no" / "r.json")], ["does not exist"]),
        ("unknown-command", ["frobnicate"], ["invalid choice: 'frobnicate'"]),
        # output files are checked before a long run starts, not when it ends
        ("bench-json-dir", ["bench", "--json", str(tmp / "no" / "b.json")],
         ["--json", "no/b.json", "does not exist"]),
        ("accuracy-plot-dir", ["accuracy", "--plot", str(tmp / "no" / "a.png")],
         ["--plot", "does not exist"]),
        ("experiment-plot-dir", ["experiment", "E1", "--plot", str(tmp / "no" / "e.png")],
         ["--plot", "does not exist"]),
        ("json-is-folder", ["accuracy", "--json", str(tmp)], ["--json", "is a folder"]),
    ]


#: Run in-process (``tissue_app.cli.main``, the same code minus the interpreter start) to keep
#: the suite short; every other case runs as a subprocess.
IN_PROCESS = {"field-nan", "lattice-limit", "scene-name", "base-file-missing", "scene-not-utf8",
              "scene-is-dir", "csv-word", "csv-incomplete", "npy-shape", "json-ragged",
              "tol-nan", "export-dir", "export-frame", "screenshot-height", "soak-tol",
              "bench-json-dir", "accuracy-plot-dir", "experiment-plot-dir", "json-is-folder"}


@pytest.fixture(scope="module")
def case_files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("user_errors")
    return {c[0]: c for c in _cases(_files(tmp), tmp)}


@pytest.fixture(scope="module")
def results(case_files):
    cases = [c for cid, c in case_files.items() if cid not in IN_PROCESS]
    with ThreadPoolExecutor(max_workers=3) as pool:
        outs = list(pool.map(lambda c: tissue(*c[1], timeout=90), cases))
    return {c[0]: (c, out) for c, out in zip(cases, outs, strict=True)}


class _Names(dict):
    def __missing__(self, key):
        return key


CASE_IDS = [c[0] for c in _cases(_Names(), Path("/x"))]


def _check(argv, code, stdout, stderr, needles):
    assert code == 2, f"{argv}: exit {code}\n{stderr[-2000:]}"
    assert "Traceback" not in stderr and "Traceback" not in stdout, stderr
    for needle in needles:
        assert needle in stderr, f"{argv}: {needle!r} not in\n{stderr}"
    assert len(stderr) < 4000, "a user error is a short message, not a dump"


@pytest.mark.parametrize("case_id", [c for c in CASE_IDS if c not in IN_PROCESS])
def test_user_error_exits_2_with_a_message_and_no_traceback(results, case_id):
    (_, argv, needles), out = results[case_id]
    _check(argv, out.returncode, out.stdout, out.stderr, needles)


@pytest.mark.parametrize("case_id", sorted(IN_PROCESS))
def test_user_error_in_process_exits_2_with_a_message(case_files, case_id, capsys):
    from tissue_app.cli import main

    _, argv, needles = case_files[case_id]
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse
        code = exc.code
    out = capsys.readouterr()
    _check(argv, code, out.out, out.err, needles)


# ------------------------------------------------------------------------------ the API
def _write_data_dir(d):
    (d / "bad_toml.toml").write_text('name = "x"\n[physics\n')
    (d / "bad_field.toml").write_text('name = "x"\n[physics]\nsubsteps = -3\n')
    (d / "nan.csv").write_text("frame,i,j,x,y,z\n0,0,0,1,2,3\n0,0,1,1,2,nan\n")
    (d / "garbage.npy").write_bytes(b"nope")
    (d / "missing_data.toml").write_text('name = "x"\n[data]\nsource = "absent.csv"\n')
    frames = np.zeros((2, 3, 3, 3))
    frames[..., 0] = np.arange(3)[:, None]
    frames[..., 1] = np.arange(3)[None, :]
    np.save(d / "good.npy", frames)
    (d / "wrong_lattice.toml").write_text(
        GOOD_SCENE.format(src="good.npy") + '[[loads]]\nparticle = 50\nforce = [0, 0, 1]\n')


@pytest.fixture(scope="module")
def data_api(tmp_path_factory):
    d = tmp_path_factory.mktemp("api_data")
    _write_data_dir(d)
    client, session = make_api(data_dir=d)
    yield client, session
    session.stop()


@pytest.mark.parametrize("name,needles", [
    ("nope", ["'nope'", "no such file"]),
    ("bad_toml.toml", ["bad_toml.toml", "not valid TOML"]),
    ("bad_field.toml", ["physics.substeps", "-3"]),
    ("nan.csv", ["nan.csv", "line 3", "finite"]),
    ("garbage.npy", ["garbage.npy", "NPY"]),
    ("missing_data.toml", ["absent.csv", "not found"]),
    ("wrong_lattice.toml", ["particle", "50"]),
    ("absent.toml", ["no such file"]),
    ("", []),
    ("x" * 300, []),
])
def test_bad_scene_via_api_is_422_and_the_current_scene_keeps_running(data_api, name, needles):
    client, session = data_api
    before = client.get("/api/state").json()
    r = client.post("/api/scene", json={"name": name})
    assert r.status_code == 422, r.text
    detail = json.dumps(r.json()["detail"])
    for needle in needles:
        assert needle in detail, detail
    assert client.get("/api/health").json()["scene"] == "heart"
    seq = session.latest().seq
    assert wait_for(lambda: session.latest().seq > seq + 3, 5), "the loop stopped"
    after = client.get("/api/state").json()
    assert len(after["positions"]) == len(before["positions"]) == 256
    assert after["time"] != before["time"], "the heart stopped beating"


def test_after_refusals_a_good_file_still_loads(tmp_path):
    _write_data_dir(tmp_path)
    client, session = make_api(data_dir=tmp_path)
    try:
        assert client.post("/api/scene", json={"name": "bad_field.toml"}).status_code == 422
        ok = client.post("/api/scene", json={"name": "good.npy"})
        assert ok.status_code == 200 and ok.json()["lattice"] == [16, 16], ok.text  # default physics
        assert client.get("/api/health").json()["scene"] == "good"
    finally:
        session.stop()
