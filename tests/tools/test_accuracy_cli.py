"""`tissue accuracy --json F` writes the JSON to F and a summary for a person to stdout (before,
it also dumped the summary as JSON on stdout); without --json the JSON is stdout alone."""

import json

import tissue_tools.accuracy as accuracy

SUMMARY = {"heart": {
    "cheapest_for_error": {"0.01": {"integrator": "verlet", "dt_over_crit": 0.5, "wall_s": 0.12,
                                    "error": 0.004}},
    "unstable": [{"integrator": "symplectic", "dt_over_crit": 1.5}],
    "fastest_equilibrium": {"1e-06": {"method": "newton", "dt_over_crit": 1.0, "wall_s": 0.3}}}}


def test_the_json_goes_to_its_file_and_stdout_reads_as_text(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(accuracy, "run_accuracy", lambda **_kw: {"summary": SUMMARY, "rows": []})
    out = tmp_path / "acc.json"
    assert accuracy.main(json_path=str(out)) == 0
    stdout = capsys.readouterr().out
    assert json.loads(out.read_text())["summary"] == SUMMARY
    assert "{" not in stdout, stdout
    assert "error <= 0.01: verlet at dt = 0.5 dt_crit, 0.12 s" in stdout
    assert "unstable: symplectic at 1.5 dt_crit" in stdout
    assert "equilibrium to 1e-06: newton" in stdout
    assert accuracy.main() == 0  # no --json: stdout is the JSON alone (a pipe reads it)
    captured = capsys.readouterr()
    assert json.loads(captured.out)["summary"] == SUMMARY
    assert "verlet" in captured.err
