"""A worker's session journal (:mod:`tissue_app.runtime.journal`) with the SessionManager,
in-process: a manager started on the journal of one that went away restores its sessions
(id, key, owner, maker, parameters, loads); an ended session leaves no record; bad records
are skipped with their name logged and never stop the restore; the store is bounded.
Over real sockets with a killed worker: tests/reliability/test_worker_restore.py."""

from __future__ import annotations

import json
import logging
import os
import stat
import time

import pytest

from tissue.simulation import build_simulation
from tissue_app.runtime.journal import SessionJournal
from tissue_app.runtime.sessions import SessionManager

OWNER = "0123456789abcdef0123456789abcdef"
K = 137.5  # structural k no scene starts with (force/mm)
LOAD = {"particle": 5, "force": [0.0, 0.0, 3.25]}


def _manager(tmp_path, max_sessions: int = 3, **kw) -> SessionManager:
    journal = SessionJournal(tmp_path / "w1", "w1-", **kw)
    m = SessionManager(build_simulation, "heart", mode="private", max_sessions=max_sessions,
                       idle_minutes=60, id_prefix="w1-", journal=journal)
    m.start()
    return m


def _wait_record(m: SessionManager, sid: str, pred) -> dict:
    """The record file of ``sid`` once ``pred(record)`` holds (written after its commands)."""
    path = m.journal.path(sid)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        if path.exists():
            rec = json.loads(path.read_text())
            if pred(rec):
                return rec
        time.sleep(0.02)
    raise AssertionError(f"no such record of {sid}: {path.read_text() if path.exists() else None}")


def _changed(m: SessionManager, sid: str) -> dict:
    """Session ``sid`` with structural k = K and LOAD, as its record shows it."""
    loop = m.get(sid).loop
    loop.call(lambda sim: sim.update_params({"physics": {"structural": {"k": K}}}))
    loop.call(lambda sim: sim.set_load(LOAD["particle"], LOAD["force"]))
    return _wait_record(m, sid, lambda r: r["params"]["physics"]["structural"]["k"] == K
                        and r["loads"] == [LOAD])


def test_a_new_manager_on_the_journal_restores_each_session_and_its_owner(tmp_path, caplog):
    first = _manager(tmp_path)
    try:
        mine = first.create(origin="tab", owner=OWNER, client="10.0.0.7")
        rest = first.create(origin="rest", client="10.0.0.8")
        _changed(first, mine.id)
        key, rest_key = mine.key, rest.key
    finally:
        first.stop()  # its process ends: the records stay
    second = _manager(tmp_path)
    try:
        with caplog.at_level(logging.INFO, "tissue.sessions"):
            restored = second.restore()
        assert sorted(restored) == sorted([mine.id, rest.id])
        back = second.get(mine.id)
        assert (back.origin, back.owner, back.client, back.key) == ("tab", OWNER, "10.0.0.7", key)
        assert back.created == pytest.approx(mine.created)
        assert back.owned_by(OWNER, None) and back.owned_by(None, key)
        wrong = ("A" if key[0] != "A" else "B") + key[1:]
        assert not back.owned_by(None, wrong) and not back.owned_by("f" * 32, None)
        assert not second.get(rest.id).owned_by(None, key)  # keys stay their own session's
        assert second.get(rest.id).owned_by(None, rest_key)
        params = back.loop.call(lambda sim: sim.params())
        assert params["physics"]["structural"]["k"] == K
        assert back.loop.call(lambda sim: sim.loads()) == [LOAD]
        assert second.get(rest.id).loop.call(lambda sim: sim.params())["physics"][
            "structural"]["k"] != K
        assert back.loop.running and second.count() == 2
        assert f"session {mine.id} restored" in caplog.text
        assert "restart from rest" in caplog.text
        # the restored session is journaled again: a later change is recorded too
        back.loop.call(lambda sim: sim.update_params({"physics": {"structural": {"k": 12.5}}}))
        _wait_record(second, mine.id, lambda r: r["params"]["physics"]["structural"]["k"] == 12.5)
    finally:
        second.stop()


def test_an_ended_session_leaves_no_record_and_records_are_private(tmp_path):
    m = _manager(tmp_path)
    try:
        a, b = m.create(), m.create()
        for s in (a, b):
            assert m.journal.path(s.id).exists()
        assert stat.S_IMODE(os.stat(m.journal.dir).st_mode) == 0o700
        assert stat.S_IMODE(os.stat(m.journal.path(a.id)).st_mode) == 0o600
        assert m.delete(a.id)
        assert not m.journal.path(a.id).exists()
        m.idle_s = 0.0  # released for idleness: gone too
        assert m.reap() == [b.id]
        assert sorted(p.name for p in m.journal.dir.iterdir()) == []  # no temporary files
        assert "default.json" not in os.listdir(m.journal.dir)
    finally:
        m.stop()


def test_bad_records_are_skipped_with_their_name_logged_and_removed(tmp_path, caplog):
    first = _manager(tmp_path)
    try:
        good = first.create(client="10.0.0.9")
        rec = _changed(first, good.id)
    finally:
        first.stop()
    d = tmp_path / "w1"

    def put(name: str, data) -> None:
        (d / name).write_text(data if isinstance(data, str) else json.dumps(data))

    put("w1-0000000a.json", "{not json")
    put("w1-0000000b.json", {**rec, "id": "w1-0000000c"})  # not its file's id
    put("w2-0000000d.json", {**rec, "id": "w2-0000000d"})  # another worker's
    put("w1-0000000e.json", {**rec, "id": "w1-0000000e", "owner": "../../etc"})
    put("w1-0000000f.json", {**rec, "id": "w1-0000000f",
                             "params": {"physics": {"structural": {"k": -5}}}})
    put("w1-00000010.json", {**rec, "id": "w1-00000010", "scene": "/etc/passwd"})
    put("w1-00000011.json", {**rec, "id": "w1-00000011", "loads": [{"particle": 10**9,
                                                                     "force": [1, 0, 0]}]})
    put("notes.txt", "hello")
    second = _manager(tmp_path, max_sessions=3)
    try:
        with caplog.at_level(logging.INFO):
            restored = second.restore(scene_ok=lambda spec: spec != "/etc/passwd")
        assert restored == [good.id]
        assert second.get(good.id).loop.call(
            lambda sim: sim.params())["physics"]["structural"]["k"] == K
        for name in ("w1-0000000a.json", "w1-0000000b.json", "w2-0000000d.json",
                     "w1-0000000e.json", "notes.txt"):
            assert f"journal record {name} skipped" in caplog.text, name
        for sid in ("w1-0000000f", "w1-00000010", "w1-00000011"):
            assert f"journal record {sid} skipped" in caplog.text, sid
        assert sorted(os.listdir(d)) == [f"{good.id}.json"]  # the bad ones removed
        assert second.get("w1-0000000f") is None
    finally:
        second.stop()


def test_the_journal_is_bounded(tmp_path, caplog):
    first = _manager(tmp_path, max_sessions=3)
    try:
        ids = [first.create().id for _ in range(3)]
    finally:
        first.stop()
    os.utime(first.journal.path(ids[0]), (1, 1))  # the oldest record
    second = _manager(tmp_path, max_sessions=2)  # --max-sessions lowered meanwhile
    try:
        with caplog.at_level(logging.INFO):
            restored = second.restore()
        assert sorted(restored) == sorted(ids[1:])
        assert f"journal record {ids[0]} skipped and removed: already 2 sessions" \
            in caplog.text
    finally:
        second.stop()
    tiny = SessionJournal(tmp_path / "tiny", "w1-", max_bytes=1500)
    m = SessionManager(build_simulation, "heart", mode="private", max_sessions=3,
                       idle_minutes=60, id_prefix="w1-", journal=tiny)
    m.start()
    try:
        s = m.create()
        before = tiny.path(s.id).read_text()
        with caplog.at_level(logging.WARNING, "tissue.journal"):
            s.loop.call(lambda sim: [sim.set_load(i, [0.0, 0.0, 1.0]) for i in range(40)])
            deadline = time.monotonic() + 5
            while "not written" not in caplog.text and time.monotonic() < deadline:
                time.sleep(0.02)
        assert f"journal record of session {s.id} not written" in caplog.text
        assert tiny.path(s.id).read_text() == before  # the last record that fit is kept
        assert os.path.getsize(tiny.path(s.id)) <= 1500
    finally:
        m.stop()
