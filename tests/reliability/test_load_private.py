"""Issue 13: a short ``tissue load --mode private`` (the capacity run's small sibling).

Runs the real command (it starts its own ``tissue serve --mode private`` child): first one
tab alone for a baseline, then three tabs, each dragging its own tissue. The machine is
shared, so the rate bound is relative to the baseline measured the same minute; the absolute
capacity (>= 30 updates/s per tab) is the full run in docs/classroom.md.
"""

from __future__ import annotations

import json

from .conftest import tissue


def _run(tmp_path, n: int, seconds: int) -> dict:
    out_json = tmp_path / f"private-{n}.json"
    out = tissue("load", "--mode", "private", "--clients", str(n), "--seconds", str(seconds),
                 "--sample", "1", "--json", str(out_json), timeout=60 + 4 * seconds)
    assert out.returncode in (0, 1), out.stderr
    assert "Traceback" not in out.stderr and "| clients |" in out.stdout
    return json.loads(out_json.read_text())


def test_private_load_short(tmp_path):
    base = _run(tmp_path, 1, 6)
    assert base["errors"] == [] and base["sessions_dragged"] == 1
    b = base["updates_per_s"]["min"]
    assert b > 5, base["updates_per_s"]
    r = _run(tmp_path, 3, 12)
    assert r["errors"] == [], r["errors"]
    assert r["exit_code"] == 0, "the server stops cleanly on SIGTERM"
    assert r["sessions_seen"] == 3 and r["distinct_owners"] == 3, "a tissue per tab"
    assert r["sessions_dragged"] == 3, "every tab's drag reached its own session"
    assert r["nonfinite"] == 0
    # three tissues on two shared cores: each tab keeps a fair share of one tab's rate
    assert r["updates_per_s"]["min"] >= 0.4 * b, (b, r["updates_per_s"])
    assert all(f > 20 for f in r["session_fps"]), r["session_fps"]
    assert len(r["rss_mb"]["samples"]) >= 8 and r["rss_mb"]["max"] > base["rss_mb"]["max"]
    assert r["cpu_ms_per_session_frame"] > 0
