"""Issue 6.6 / 6.7: short versions of ``tissue load`` and ``tissue soak``.

Both run the real commands (subprocesses), which start their own ``tissue serve``
child on free 127.0.0.1 ports, and read the JSON reports. The full-length runs
(``tissue load --minutes 5``, ``tissue soak --minutes 30``) are documented, with their
figures, in docs/reliability.md (Load and soak).

These machines are shared (2 cores, other jobs): the rate and gap bounds here are loose
(a deadlock or a stalled loop still fails them) and scale with the session's measured
baseline (tests/timing.py: a loaded machine gives a slow pass); the strict ones are in the
full runs.
"""

from __future__ import annotations

import json

import timing

from .conftest import tissue


def test_load_short(tmp_path):
    out_json = tmp_path / "load.json"
    out = tissue("load", "--seconds", "10", "--clients", "3", "--sample", "1",
                 "--json", str(out_json), timeout=timing.limit(150))
    assert out.returncode in (0, 1), out.stderr
    assert "Traceback" not in out.stderr
    r = json.loads(out_json.read_text())
    assert r["command"] == "load" and r["clients"] == 3
    assert r["errors"] == [], r["errors"]
    assert r["viewer"]["disconnected"] == 0
    assert r["viewer"]["nonfinite_values_client0"] == 0 and r["rest"]["nonfinite_values"] == 0
    gap = timing.limit(5)
    assert r["viewer"]["max_gap_s"] < gap and r["rest"]["max_gap_s"] < gap, "a stall"
    assert r["viewer"]["mesh_updates_per_s_client0"] > timing.rate(10)
    assert all(c["messages"] > 10 * timing.rate(5) for c in r["viewer"]["per_client"])
    assert r["rest"]["requests_ok"] > 10 * timing.rate(10)
    assert r["rest"]["achieved_hz"] > timing.rate(10)
    assert r["server_fps"]["median"] > timing.rate(20)
    samples = r["rss_mb"]["samples"]
    assert len(samples) >= 8 and all(m > 50 for _, m in samples)
    assert r["rss_mb"]["growth_mb"] < 50
    assert r["server_pid_exit_code"] == 0, "the server stops cleanly on SIGTERM"
    assert "PASSED" in out.stdout or "FAILED" in out.stdout


def test_soak_short(tmp_path):
    out_json = tmp_path / "soak.json"
    out = tissue("soak", "--seconds", "25", "--seed", "1", "--sample", "2",
                 "--json", str(out_json), timeout=timing.limit(150))
    assert out.returncode in (0, 1), out.stderr
    assert "Traceback" not in out.stderr
    r = json.loads(out_json.read_text())
    assert r["errors"] == [], r["errors"]
    assert r["drags"] >= 4
    assert r["releases"]["disconnect"] >= 1, "seed 1 releases drags 2 and 3 by disconnecting"
    assert r["checks"]["every_release_settled"], r["unsettled"]
    assert r["checks"]["no_drift"], r["drifted"]
    assert r["checks"]["drags_pulled"], r["no_pull"]
    assert r["dev_during_drag_mm"]["median"] > 10 * r["tol_mm"], "the drags really pulled"
    assert r["max_dev_after_settle_mm"] < r["tol_mm"]
    assert r["settle_s"]["max"] <= r["settle_limit_s"]
    assert r["rss_mb"]["growth_mb"] < 30
    assert r["server_exit_code"] == 0
    assert out.returncode == 0, out.stdout
