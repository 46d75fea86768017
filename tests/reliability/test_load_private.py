"""Issue 13: a short ``tissue load --mode private`` (the capacity run's small sibling).

Runs the real command (it starts its own ``tissue serve --mode private`` child): first one
tab alone for a baseline, then three tabs, two dragging their own tissue, one watching. The machine is
shared, so the rate bound is relative to the baseline measured the same minute; the absolute
capacity (>= 30 updates/s per tab) is the full run in docs/classroom.md.
"""

from __future__ import annotations

import json

import pytest

from .conftest import tissue


def _run(tmp_path, n: int, seconds: int, *extra: str) -> dict:
    out_json = tmp_path / f"private-{n}.json"
    out = tissue("load", "--mode", "private", "--clients", str(n), "--seconds", str(seconds),
                 "--sample", "1", "--json", str(out_json), *extra, timeout=60 + 4 * seconds)
    assert out.returncode in (0, 1), out.stderr
    assert "Traceback" not in out.stderr and "| clients |" in out.stdout
    return json.loads(out_json.read_text())


def test_private_load_short(tmp_path):
    base = _run(tmp_path, 1, 6)
    assert base["errors"] == [] and base["sessions_dragged"] == 1
    b = base["updates_per_s"]["min"]
    assert b > 5, base["updates_per_s"]
    r = _run(tmp_path, 3, 12, "--dragging", "2")
    assert r["errors"] == [], r["errors"]
    assert r["exit_code"] == 0, "the server stops cleanly on SIGTERM"
    assert r["sessions_seen"] == 3 and r["distinct_owners"] == 3, "a tissue per tab"
    assert (r["dragging"], r["watching"]) == (2, 1)
    assert r["sessions_dragged"] == 2, "every dragging tab's drag reached its own session"
    # every tab's traffic is measured; a watching tab plays the beat itself (as a page does)
    traffic, played = r["bytes_per_s"], r["page_played_share"]
    assert len(traffic["per_client"]) == 3 and traffic["dragging"]["min"] > 10_000, traffic
    assert 0 < traffic["watching"]["max"] < 0.1 * traffic["dragging"]["min"], traffic
    assert played["watching"]["min"] > 0.8 and played["dragging"]["max"] < 0.5, played
    assert r["nonfinite"] == 0
    # streamed, a tissue that only beats comes at the watch rate (30 frames/s), never faster
    s = _run(tmp_path, 1, 8, "--dragging", "0", "--stream-all")
    assert s["page_played_share"]["watching"]["max"] == 0 and s["bytes_per_s"]["watching"]["min"] > 10_000
    assert 20 < s["updates_per_s_by_role"]["watching"]["max"] <= 33, s["updates_per_s_by_role"]
    # three tissues on two shared cores: each tab keeps a fair share of one tab's rate
    assert r["updates_per_s"]["min"] >= 0.4 * b, (b, r["updates_per_s"])
    fps = sorted(r["session_fps"])  # the watcher's session computes a frame a second
    assert fps[0] < 3 and all(f > 20 for f in fps[1:]), r["session_fps"]
    # every tab's session's p95, by the tab's role
    roles = r["session_frame_ms"]["p95_by_role"]
    assert roles["dragging"]["max"] > 0 and roles["watching"]["max"] > 0, roles
    top = max(roles["dragging"]["max"], roles["watching"]["max"])
    assert top == pytest.approx(r["session_frame_ms"]["p95_max"], abs=0.01), roles
    assert len(r["rss_mb"]["samples"]) >= 8 and r["rss_mb"]["max"] > base["rss_mb"]["max"]
    assert r["cpu_ms_per_session_frame"] > 0 and r["cpu_ms_per_update"] > 0
    # each process's CPU per frame of its own sessions (--workers auto: one per core)
    procs = r["by_process"]
    assert "main" in procs and set(procs) - {"main"} <= {f"w{k}-" for k in range(1, 64)}, procs
    assert sum(p["session_fps"] for p in procs.values()) == pytest.approx(
        sum(r["session_fps"]), abs=0.1 * len(procs)), (procs, r["session_fps"])
    for key, p in procs.items():
        assert p["cpu_pct_one_core"] > 0, (key, p)
        if p["session_fps"]:
            assert p["cpu_ms_per_session_frame"] == pytest.approx(
                10 * p["cpu_pct_one_core"] / p["session_fps"], rel=0.01), (key, p)
    # every tab got its first frame, after the first connect and before the run's end
    first = r["first_update_s"]
    assert first["never"] == 0 and first["n"] == 3, first
    assert 0 < first["median"] <= first["max"] < 12, first
    assert r["count_from_s"] == pytest.approx(min(5.0, 0.3 * 12), abs=0.01)  # the warm-up


def test_dragging_is_a_count_a_fraction_or_all():
    from tissue.errors import ParameterError
    from tissue_tools.capacity import dragging_count

    assert dragging_count(None, 30) == 30 and dragging_count("all", 30) == 30
    assert dragging_count("10", 30) == 10 and dragging_count("1/3", 30) == 10
    assert dragging_count("1/3", 1) == 1 and dragging_count("0", 5) == 0
    for bad, needle in (("31", "0..30"), ("-1", "0..30"), ("x", "'x'"), ("3/2", "'3/2'")):
        with pytest.raises(ParameterError, match=needle):
            dragging_count(bad, 30)
