"""Hostile files and the commands that read and write them.

Outputs: no command writes over a file it reads (same path, same inode, the names it
derives), through a symbolic link or into a device / FIFO; writes are atomic. Inputs: a
deeply nested JSON / TOML, ``/dev/zero``, a FIFO, an NPY whose header lies, a scene file
over its size limit, and measurement values beyond the scene's bounds (positions, sigma,
forces, rest) are one line naming the file (and field), exit 2, or a 422 from the API.
A report holding ``inf`` is written as valid JSON with null and a warning. ``tissue
sweep`` prints whole numbers. The suite runs in its own temporary root.

Cases that would hang or eat memory on a broken build (a FIFO, ``/dev/zero``) run as
subprocesses with a timeout and an address-space limit; the rest run in-process.
"""

from __future__ import annotations

import json
import math
import os
import resource
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from .conftest import REPO, make_api

E2 = REPO / "examples" / "calibration"
K = "physics.structural.k=10:10:10"  # one sweep point: a second of work
MINI = ('name = "mini"\n[data]\nsource = "X.csv"\nlattice = [3, 3]\nframes = 1\n'
        '[geometry.base_surface]\nenabled = false\n[physics]\nlattice = "data"\n'
        '[[loads]]\nparticle = 4\nforce = [0.0, 0.0, 1.0]\n')
#: address space of a subprocess case: a build that reads /dev/zero whole fails fast
MEMORY_LIMIT = 1536 * 1024 * 1024


def _grid_csv() -> str:
    rows = ["frame,i,j,x,y,z"] + [f"0,{i},{j},{i},{j},0" for i in range(3) for j in range(3)]
    return "\n".join(rows) + "\n"


def _measurement() -> dict:
    return json.loads((E2 / "e2_measurement.json").read_text())


def _write_e2(d: Path) -> None:
    for name in ("e2.toml", "e2_frame.json", "e2_measurement.json"):
        (d / name).write_bytes((E2 / name).read_bytes())


def _cli(argv, capsys) -> tuple[int, str, str]:
    from tissue_app.cli import main

    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


def _limited():
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def _tissue_limited(*args, timeout: float = 60.0) -> tuple[int | None, str, str]:
    """The ``tissue`` command in a subprocess with an address-space limit; code None when it
    did not finish within ``timeout`` seconds (a read that blocks)."""
    env = {k: v for k, v in os.environ.items() if k != "TISSUE_TOKEN"}
    try:
        r = subprocess.run([sys.executable, "-m", "tissue_app.cli", *map(str, args)],
                           capture_output=True, text=True, timeout=timeout, env=env, cwd=REPO,
                           preexec_fn=_limited)
    except subprocess.TimeoutExpired as exc:
        return None, str(exc.stdout or ""), str(exc.stderr or "")
    return r.returncode, r.stdout, r.stderr


def _one_line_exit_2(code, out, err, needles) -> None:
    assert code == 2, f"exit {code}\n{err[-3000:]}"
    assert "Traceback" not in err + out, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    for needle in needles:
        assert needle in lines[0], f"{needle!r} not in {lines[0]!r}"


# ----------------------------------------------------------------- outputs over inputs
@pytest.fixture
def files(tmp_path):
    """A 3 x 3 data file, a scene naming it, the E2 example (scene, frame, measurement)."""
    (tmp_path / "X.csv").write_text(_grid_csv())
    (tmp_path / "mini.toml").write_text(MINI)
    _write_e2(tmp_path)
    return tmp_path


def _fit(d: Path, *more) -> list:
    return ["calibrate", d / "e2_measurement.json", "--scene", d / "e2.toml", "--fit",
            "structural.k", *more]


def _scene_with_base(d: Path, scene_name: str, base: str) -> Path:
    """A scene whose base surface is the height image ``base`` (a real PNG)."""
    from PIL import Image

    Image.fromarray(np.full((8, 8), 128, dtype=np.uint8)).save(d / base)
    p = d / scene_name
    p.write_text(f'name = "b"\n[geometry.base_surface]\nsource = "{base}"\n')
    return p


OVERWRITES = {
    # the CSV name derived from --json is the input data file
    "sweep-csv-beside-json": (lambda d: ["sweep", d / "X.csv", "--vary", K, "--scheduler",
                                         "serial", "--json", d / "X.json"],
                              ["X.csv", "X.json"]),
    "sweep-csv-is-the-scene": (lambda d: ["sweep", d / "mini.toml", "--vary", K, "--scheduler",
                                          "serial", "--csv", d / "mini.toml"], ["mini.toml"]),
    "sweep-csv-is-the-scenes-data": (lambda d: ["sweep", d / "mini.toml", "--vary", K,
                                                "--scheduler", "serial", "--csv", d / "X.csv"],
                                     ["X.csv", "data.source"]),
    "calibrate-json-is-the-measurement": (lambda d: _fit(d, "--json", d / "e2_measurement.json"),
                                          ["--json", "e2_measurement.json"]),
    "calibrate-out-is-the-scene": (lambda d: _fit(d, "--out", d / "e2.toml"),
                                   ["--out", "e2.toml"]),
    "calibrate-plot-is-the-scenes-data": (lambda d: _fit(d, "--plot", d / "e2_frame.json"),
                                          ["e2_frame.json", "data.source"]),
    "calibrate-json-through-dotdot": (lambda d: _fit(d, "--json", d / "sub" / ".." /
                                                     "e2_measurement.json"),
                                      ["e2_measurement.json"]),
    "calibrate-json-hard-link": (lambda d: (os.link(d / "e2_measurement.json", d / "hard.json"),
                                            _fit(d, "--json", d / "hard.json"))[1],
                                 ["hard.json", "e2_measurement.json"]),
    "export-out-is-the-scene": (lambda d: ((d / "s.stl").write_text(MINI),
                                           ["export", d / "s.stl", "--out", d / "s.stl"])[1],
                                ["s.stl"]),
    "export-obj-texture-is-the-base-surface": (
        lambda d: ["export", _scene_with_base(d, "b.toml", "m_texture.png"), "--out", d / "m.obj"],
        ["m_texture.png", "geometry.base_surface.source"]),
    "screenshot-out-is-the-base-surface": (
        lambda d: ["screenshot", "--scene", _scene_with_base(d, "b.toml", "base.png"), "--out",
                   d / "base.png"], ["base.png"]),
}


def _snapshot(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in d.iterdir() if p.is_file()}


@pytest.mark.parametrize("case", sorted(OVERWRITES))
def test_no_command_writes_over_a_file_it_reads(files, case, capsys):
    (files / "sub").mkdir()
    argv_of, needles = OVERWRITES[case]
    argv = argv_of(files)
    before = _snapshot(files)
    code, out, err = _cli(argv, capsys)
    _one_line_exit_2(code, out, err, ["would overwrite", "a file this command reads", *needles])
    assert _snapshot(files) == before, "an input (or anything else) was written"


def test_an_output_symlink_is_refused_and_its_target_untouched(files, tmp_path_factory, capsys):
    victim = tmp_path_factory.mktemp("elsewhere") / "victim.txt"
    victim.write_text("precious\n")
    os.symlink(victim, files / "out.json")
    code, out, err = _cli(["sweep", files / "mini.toml", "--vary", K, "--scheduler", "serial",
                           "--json", files / "out.json"], capsys)
    _one_line_exit_2(code, out, err, ["out.json", "symbolic link", str(victim)])
    assert victim.read_text() == "precious\n"
    assert (files / "out.json").is_symlink() and not (files / "out.csv").exists()


def test_two_outputs_naming_one_file_are_refused(files, capsys):
    code, out, err = _cli(["sweep", files / "mini.toml", "--vary", K, "--scheduler", "serial",
                           "--json", files / "r.json", "--csv", files / "r.json"], capsys)
    _one_line_exit_2(code, out, err, ["--json", "--csv", "the same file"])
    assert not (files / "r.json").exists()


def test_an_output_that_is_a_fifo_is_refused_without_blocking(files):
    os.mkfifo(files / "pipe.json")
    code, out, err = _tissue_limited("sweep", files / "mini.toml", "--vary", K, "--scheduler",
                                     "serial", "--json", files / "pipe.json", timeout=60)
    _one_line_exit_2(code, out, err, ["pipe.json", "FIFO", "not a regular file"])


def test_every_command_names_its_file_arguments():
    from tissue_app.cli import build_parser
    from tissue_app.file_args import FILE_ROLES

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert set(FILE_ROLES) == set(sub.choices), "a command without its file roles"
    for name, roles in FILE_ROLES.items():
        dests = {a.dest for a in sub.choices[name]._actions}
        named = set(roles.inputs) | set(roles.scenes) | set(roles.outputs)
        assert named <= dests, (name, named - dests)
        for opt in ("json", "plot", "out", "csv"):  # every file-naming option is an output
            action = next((a for a in sub.choices[name]._actions if a.dest == opt), None)
            if action is not None and action.nargs != 0 and not (name == "bench" and
                                                                 opt == "plot"):
                assert opt in roles.outputs, (name, opt)


# ------------------------------------------------------------------------ atomic writes
def test_a_write_replaces_a_symlink_and_leaves_its_target_untouched(tmp_path):
    from tissue.files import write_file_text

    target = tmp_path / "target.txt"
    target.write_text("precious\n")
    os.symlink(target, tmp_path / "link.txt")
    write_file_text(tmp_path / "link.txt", "new\n")
    assert target.read_text() == "precious\n"
    assert not (tmp_path / "link.txt").is_symlink()
    assert (tmp_path / "link.txt").read_text() == "new\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.txt", "target.txt"]


def test_a_failed_write_leaves_the_old_file_and_no_half_file(tmp_path, monkeypatch):
    import matplotlib.figure

    from tissue.errors import TissueError
    from tissue.studies.sweep import plot_sweep

    def half_then_fail(self, fname, *args, **kwargs):
        Path(fname).write_bytes(b"\x89PNG half")
        raise OSError("No space left on device")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", half_then_fail)
    out = tmp_path / "plot.png"
    out.write_bytes(b"the previous plot")
    result = {"vary": {"physics.structural.k": [10, 20]},
              "points": [{"physics.structural.k": 10, "wall_time": 0.1},
                         {"physics.structural.k": 20, "wall_time": 0.2}]}
    with pytest.raises(TissueError, match=r"plot.png: cannot write \(No space left on device\)"):
        plot_sweep(result, str(out), ["wall_time"])
    assert out.read_bytes() == b"the previous plot"
    assert [p.name for p in tmp_path.iterdir()] == ["plot.png"], "a temporary file was left"


def test_outputs_of_a_sweep_are_written_whole(files, capsys):
    code, out, err = _cli(["sweep", files / "mini.toml", "--vary", K, "--scheduler", "serial",
                           "--json", files / "r.json"], capsys)
    assert code == 0, err
    assert json.loads((files / "r.json").read_text())["points"][0]["steps"] > 0
    assert (files / "r.csv").read_text().splitlines()[0].startswith("physics.structural.k,")
    assert not [p for p in files.iterdir() if p.name.startswith(".")], "temporary files left"


# ------------------------------------------------------------------------ hostile inputs
def _hostile(d: Path) -> dict[str, Path]:
    """The hostile input files in ``d``."""
    f = {}
    (d / "nested.json").write_text("[" * 100_000)
    f["nested.json"] = d / "nested.json"
    (d / "nested.toml").write_text('name = "x"\nv = ' + "[" * 100_000 + "\n")
    f["nested.toml"] = d / "nested.toml"
    (d / "data_nested.json").write_text('{"frames": ' + "[" * 100_000)
    f["data_nested.json"] = d / "data_nested.json"
    (d / "big.toml").write_text('name = "x"\n' + "# padding\n" * 120_000)
    f["big.toml"] = d / "big.toml"
    with open(d / "lies.npy", "wb") as fh:  # claims 10^10 float64 (80 GB), holds none
        np.lib.format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False,
                                                  "shape": (10**10,)})
    f["lies.npy"] = d / "lies.npy"
    for name in ("fifo.json", "fifo.toml", "fifo.csv", "fifo_base.csv"):
        os.mkfifo(d / name)
        f[name] = d / name
    os.symlink("/dev/zero", d / "zero.npy")
    os.symlink("/dev/zero", d / "zero.png")
    f["zero.npy"] = d / "zero.npy"
    (d / "base_fifo.toml").write_text('name = "x"\n[geometry.base_surface]\n'
                                      'source = "fifo_base.csv"\n')
    (d / "base_zero.toml").write_text('name = "x"\n[geometry.base_surface]\nsource = "zero.png"\n')
    f["base_fifo.toml"], f["base_zero.toml"] = d / "base_fifo.toml", d / "base_zero.toml"
    meas = _measurement()

    def variant(name, edit):
        m = json.loads(json.dumps(meas))
        edit(m)
        (d / name).write_text(json.dumps(m))
        f[name] = d / name

    variant("sigma_tiny.json", lambda m: m.update(sigma=1e-300))
    variant("sigma_huge.json", lambda m: m["cases"][0].update(sigma=1e10))
    variant("far.json", lambda m: m["cases"][0]["positions"].__setitem__(1, [1e300, 0, 0]))
    variant("force.json", lambda m: m["cases"][0]["loads"][0].update(force=[0, 0, 1e300]))
    variant("rest.json", lambda m: m.update(rest=[[[1e300 * (i - 1), j, 0] for j in range(3)]
                                                  for i in range(3)]))
    variant("rest_point.json", lambda m: m.update(rest=[[[1, 2, 3]] * 3] * 3))
    (d / "huge.csv").write_text(_grid_csv().replace("\n0,2,2,2,2,0", "\n0,2,2,1e300,2,0"))
    f["huge.csv"] = d / "huge.csv"
    variant("series.json", lambda m: m.update(series=[{
        "times": [0.1], "loads": [{"particle": 4, "force": [0, 0, 1]}],
        "positions": [[None, [0, 0, 1e12]] + [None] * 7]}]))
    return f


def _e2_fit(meas: Path) -> list:
    return ["calibrate", meas, "--scene", E2 / "e2.toml", "--fit", "structural.k"]


#: (argv, needles); every case: exit 2, one line on stderr, no traceback
HOSTILE = {
    "measurement-nested-json": (lambda f: _e2_fit(f["nested.json"]),
                                ["nested.json", "nested too deeply"]),
    "scene-nested-toml": (lambda f: ["run", f["nested.toml"], "--steps", "1"],
                          ["nested.toml", "nested too deeply"]),
    "data-nested-json": (lambda f: ["run", f["data_nested.json"], "--steps", "1"],
                         ["data_nested.json", "nested too deeply"]),
    "scene-over-its-size-limit": (lambda f: ["run", f["big.toml"], "--steps", "1"],
                                  ["big.toml", "expected at most 1048576 bytes"]),
    "npy-header-claims-more-than-the-file": (lambda f: ["run", f["lies.npy"], "--steps", "1"],
                                             ["lies.npy", "header claims", "(10000000000,)"]),
    "measurement-sigma-tiny": (lambda f: _e2_fit(f["sigma_tiny.json"]),
                               ["sigma_tiny.json", "sigma = 1e-300", "1e-09 .. 1000 x"]),
    "measurement-sigma-huge": (lambda f: _e2_fit(f["sigma_huge.json"]),
                               ["cases[0].sigma = 1e+10", "diagonal D = 9.02549 mm"]),
    "measurement-position-far": (lambda f: _e2_fit(f["far.json"]),
                                 ["far.json", "cases[0].positions[1] = [1e+300, 0, 0]",
                                  "expected at most 9025.49 mm", "1000 x"]),
    "measurement-series-position-far": (lambda f: _e2_fit(f["series.json"]),
                                        ["series[0].positions[0][1]", "1e+12"]),
    "measurement-force-huge": (lambda f: _e2_fit(f["force.json"]),
                               ["force.json", "cases[0].loads[0].force", "magnitude 1e+300",
                                "k = 5"]),
    "measurement-rest-huge": (lambda f: _e2_fit(f["rest.json"]),
                              ["rest.json", "rest[0][0] = [-1e+300, 0, 0]", "within +-1e+12 mm"]),
    "measurement-rest-one-point": (lambda f: _e2_fit(f["rest_point.json"]),
                                   ["rest_point.json", "diagonal is 0 mm",
                                    "finite, non-zero size"]),
    "data-coordinate-huge": (lambda f: ["run", f["huge.csv"], "--steps", "1"],
                             ["huge.csv", "x = 1e+300", "expected |x| <= 1e+12"]),
}
#: cases that block or read without end on a broken build: subprocesses with limits
BLOCKING = {
    "measurement-dev-zero": (lambda f: _e2_fit("/dev/zero"),
                             ["/dev/zero", "measurement file", "character device"]),
    "measurement-fifo": (lambda f: _e2_fit(f["fifo.json"]), ["fifo.json", "FIFO"]),
    "scene-dev-zero": (lambda f: ["run", "/dev/zero", "--steps", "1"],
                       ["/dev/zero", "scene file", "character device"]),
    "scene-fifo": (lambda f: ["run", f["fifo.toml"], "--steps", "1"], ["fifo.toml", "FIFO"]),
    "data-fifo": (lambda f: ["run", f["fifo.csv"], "--steps", "1"],
                  ["fifo.csv", "not a regular file"]),
    "data-dev-zero-link": (lambda f: ["run", f["zero.npy"], "--steps", "1"],
                           ["zero.npy", "not a regular file"]),
    "base-surface-fifo": (lambda f: ["run", f["base_fifo.toml"], "--steps", "1"],
                          ["fifo_base.csv", "base-surface file", "FIFO"]),
    "height-image-dev-zero": (lambda f: ["run", f["base_zero.toml"], "--steps", "1"],
                              ["zero.png", "height image", "character device"]),
}


@pytest.fixture(scope="module")
def hostile(tmp_path_factory):
    return _hostile(tmp_path_factory.mktemp("hostile"))


@pytest.fixture(scope="module")
def blocking_results(hostile):
    with ThreadPoolExecutor(max_workers=3) as pool:
        futures = {case: pool.submit(_tissue_limited, *argv(hostile), timeout=60)
                   for case, (argv, _) in BLOCKING.items()}
        return {case: fut.result() for case, fut in futures.items()}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_a_hostile_input_is_one_line_and_exit_2(hostile, case, capsys):
    argv, needles = HOSTILE[case]
    _one_line_exit_2(*_cli(argv(hostile), capsys), needles)


@pytest.mark.parametrize("case", sorted(BLOCKING))
def test_a_device_or_fifo_input_is_refused_without_reading_it(blocking_results, case):
    code, out, err = blocking_results[case]
    assert code is not None, f"{case}: still reading after 60 s"
    _one_line_exit_2(code, out, err, BLOCKING[case][1])


def test_the_read_cap_holds_when_stat_says_less(tmp_path):
    from tissue.errors import DataError
    from tissue.files import read_file_bytes

    maps = Path("/proc/self/maps")  # a regular file whose stat size is 0
    assert maps.stat().st_size == 0 and len(maps.read_bytes()) > 200
    with pytest.raises(DataError, match=r"maps: data file of more than 200 bytes \(stat said 0\)"):
        read_file_bytes(maps, limit=200)
    assert len(read_file_bytes(maps, limit=1 << 20)) > 200


def test_a_report_holding_inf_is_valid_json_with_null_and_a_warning(tmp_path, monkeypatch,
                                                                    capsys):
    import tissue.calibration.report as report_module

    real = report_module.calibrate

    def with_inf(*args, **kwargs):
        rep = real(*args, **kwargs)
        rep["cost"] = math.inf
        rep["parameters"][0]["stderr"] = -math.inf
        return rep

    monkeypatch.setattr(report_module, "calibrate", with_inf)
    out = tmp_path / "report.json"
    code, _, err = _cli(_e2_fit(E2 / "e2_measurement.json") + ["--json", out], capsys)
    assert code == 0, err
    assert "Traceback" not in err
    doc = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    assert doc["cost"] is None and doc["parameters"][0]["stderr"] is None
    assert doc["parameters"][0]["value"] > 0
    assert any("non-finite" in w and "cost" in w for w in doc["warnings"]), doc["warnings"]
    assert "warning:" in err and "parameters[0].stderr" in err


# ------------------------------------------------------------------------ the REST API
@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("api_hostile")
    _write_e2(d)
    (d / "nested.json").write_text('{"cases": ' + "[" * 100_000)
    (d / "nested.toml").write_text('name = "x"\nv = ' + "{a = " * 50_000 + "\n")
    os.mkfifo(d / "fifo.json")
    return d


@pytest.fixture(scope="module")
def e2_api(data_dir):
    client, session = make_api(data_dir=data_dir, scene=str(E2 / "e2.toml"))
    yield client
    session.stop()


def _post_within(client, path: str, body: dict, fifo: Path | None = None, timeout=30.0):
    """POST from a thread; None when no answer came within ``timeout`` s (a blocked read,
    then released by opening ``fifo`` for writing)."""
    box = {}
    t = threading.Thread(target=lambda: box.update(r=client.post(path, json=body)), daemon=True)
    t.start()
    t.join(timeout)
    if t.is_alive() and fifo is not None:
        fd = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)  # the blocked reader gets EOF
        os.close(fd)
        t.join(10)
    return box.get("r")


@pytest.mark.parametrize("name,needles", [
    ("nested.json", ["nested.json", "nested too deeply"]),
    ("fifo.json", ["fifo.json"]),  # the data-dir lookup refuses it before any read
])
def test_a_hostile_measurement_file_is_422_naming_it(e2_api, data_dir, name, needles):
    r = _post_within(e2_api, "/api/calibrate", {"measurement": name, "fit": ["structural.k"]},
                     fifo=data_dir / name if name.startswith("fifo") else None)
    assert r is not None, "no answer: the request blocked on the file"
    assert r.status_code == 422, r.text
    for needle in needles:
        assert needle in r.json()["detail"], r.text
    assert e2_api.get("/api/health").status_code == 200


def test_a_deeply_nested_scene_file_is_422_and_the_scene_stays(e2_api):
    r = e2_api.post("/api/scene", json={"name": "nested.toml"})
    assert r.status_code == 422, r.text
    assert "nested.toml" in r.json()["detail"] and "nested too deeply" in r.json()["detail"]
    assert e2_api.get("/api/health").json()["scene"] == "e2-calibration"


@pytest.mark.parametrize("edit,needles", [
    pytest.param(lambda m: m["cases"][0]["positions"].__setitem__(1, [1e300, 0, 0]),
                 ["cases[0].positions[1]", "1e+300", "expected at most 9025.49 mm"],
                 id="position"),
    pytest.param(lambda m: m.update(sigma=1e-300), ["sigma = 1e-300", "diagonal D"], id="sigma"),
    pytest.param(lambda m: m["cases"][0]["loads"][0].update(force=[1e300, 0, 0]),
                 ["cases[0].loads[0].force", "magnitude 1e+300"], id="force"),
])
def test_inline_values_beyond_the_scenes_bounds_are_422(e2_api, edit, needles):
    meas = _measurement()
    edit(meas)
    r = e2_api.post("/api/calibrate", json={"measurement": meas, "fit": ["structural.k"]})
    assert r.status_code == 422, r.text
    for needle in needles:
        assert needle in r.json()["detail"], r.text


def test_a_1_mb_nested_body_is_4xx_on_a_real_server(data_dir):
    import httpx

    from tissue_app.server import TissueServer
    from tissue_tools.load import free_port

    srv = TissueServer(str(E2 / "e2.toml"), host="127.0.0.1", port=free_port(),
                       data_dir=str(data_dir)).start()
    try:
        base = srv.api_url.rstrip("/")
        prefix, suffix = '{"measurement": {"cases": ', '}, "fit": ["structural.k"]}'
        depth = 1_000_000 - len(prefix) - len(suffix)
        for body in (prefix + "[" * depth + suffix,
                     prefix + "[" * (depth // 2) + "]" * (depth // 2) + suffix):
            r = httpx.post(f"{base}/api/calibrate", content=body.encode(), timeout=60,
                           headers={"Content-Type": "application/json"})
            assert 400 <= r.status_code < 500, (r.status_code, r.text[:300])
        r = httpx.post(f"{base}/api/calibrate", json={"measurement": "nested.json",
                                                      "fit": ["structural.k"]}, timeout=60)
        assert r.status_code == 422 and "nested.json" in r.json()["detail"], r.text
        assert httpx.get(f"{base}/api/health", timeout=10).status_code == 200
    finally:
        srv.stop()


# -------------------------------------------------------------------- the sweep's table
def test_the_sweep_table_prints_whole_numbers(files, capsys):
    code, out, err = _cli(["sweep", files / "mini.toml", "--vary", K, "--scheduler", "serial",
                           "--metric", "equilibrium_error,max_displacement,steps", "--json",
                           files / "r.json"], capsys)
    assert code == 0, err
    point = json.loads((files / "r.json").read_text())["points"][0]
    assert 0 < point["equilibrium_error"] < 1e-6  # printed with an exponent
    header, row = out.splitlines()[:2]
    cells = dict(zip(header.split(), row.split(), strict=True))
    for name in ("equilibrium_error", "max_displacement", "steps"):
        assert math.isclose(float(cells[name]), point[name], rel_tol=1e-5), (name, cells[name])
    assert cells["equilibrium_error"] == f"{point['equilibrium_error']:.6g}"


# ---------------------------------------------------------------- the suite's temp root
def test_the_suite_runs_in_its_own_temporary_root():
    readme = (REPO / "README.md").read_text().splitlines()
    ci = (REPO / ".ci" / "run").read_text().splitlines()
    readme_cmd = next(ln.strip() for ln in readme if ln.startswith("    ") and "pytest" in ln)
    assert '--basetemp="$(mktemp -d)"' in readme_cmd, readme_cmd
    assert readme_cmd in [ln.strip() for ln in ci]
    assert not readme_cmd.endswith("\\"), "one line a newcomer can paste"
