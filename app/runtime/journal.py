"""A worker process's session journal: what its sessions need to come back after it dies.

A ``--workers N`` server's child K (:mod:`tissue_app.runtime.workers`) writes one small JSON
file per live session into a private directory its parent made for index K (mode 0700, files
0600: a record holds the session's key). When child K is killed (``kill -9``, the OOM
killer), the parent starts a new child K on the same directory, which restores every record
before it answers: the same id, key, owner and maker's address (so the same student keeps
access and nobody else gains it), origin, scene, parameters and constant loads.
Positions, velocities, drags and the playback frame are not recorded: a restored tissue
starts from rest.

A record is written when its session is created and whenever a batch of its commands
changed what it records (:meth:`SessionJournal.describe`), atomically (a temporary file,
then ``os.replace``: a reader sees the old record or the new one, never half of one), and
removed when the session ends. Bound: one file per live session (at most the process's
``--max-sessions``) of at most :data:`MAX_RECORD_BYTES` each; a restore takes at most
``--max-sessions`` of them (:meth:`tissue_app.runtime.sessions.SessionManager.restore`). A
file that is not a valid record is skipped, logged with its name and removed.
"""

from __future__ import annotations

import json
import logging
import os
import re
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tissue.names import MAX_LOADS

log = logging.getLogger("tissue.journal")

#: the record format's version (a record of another version is skipped)
VERSION = 1
#: largest record file (bytes): the parameter tables are ~1.2 kB, 1024 loads ~60 kB
MAX_RECORD_BYTES = 128 * 1024
#: a record's file name: its session id, then ``.json``
RECORD_RE = re.compile(r"((?:w[1-9][0-9]?-)?[0-9a-f]{8})\.json")
OWNER_RE = re.compile(r"[0-9a-f]{32}")
ORIGINS = ("tab", "rest")
#: longest scene spec (a path) a record may name (characters)
MAX_SCENE_CHARS = 4096


@dataclass(frozen=True)
class Record:
    """One session's recoverable description (see the module docstring)."""

    id: str
    key: str
    owner: str | None
    client: str | None
    origin: str
    created: float
    scene: str
    params: dict
    loads: list

    def to_json(self) -> dict:
        return {"version": VERSION, "id": self.id, "key": self.key, "owner": self.owner,
                "client": self.client, "origin": self.origin, "created": self.created,
                "scene": self.scene, "params": self.params, "loads": self.loads}


class BadRecord(ValueError):
    """A journal file that is not a record this process can restore."""


def parse_record(data: Any, sid: str, prefix: str) -> Record:
    """The Record of ``data`` (a file's JSON) for session ``sid`` of a process whose ids start
    with ``prefix``; BadRecord naming what is wrong."""
    if not isinstance(data, dict) or data.get("version") != VERSION:
        raise BadRecord(f"not a version-{VERSION} record")
    if data.get("id") != sid or not sid.startswith(prefix):
        raise BadRecord(f"its id {str(data.get('id'))[:40]!r} is not {sid!r} of this process "
                        f"(ids {prefix or 'without a prefix'}...)")
    key, owner, client = data.get("key"), data.get("owner"), data.get("client")
    if not isinstance(key, str) or not 16 <= len(key) <= 128:
        raise BadRecord("no usable key")
    if owner is not None and not (isinstance(owner, str) and OWNER_RE.fullmatch(owner)):
        raise BadRecord("its owner is not an owner id")
    if client is not None and not (isinstance(client, str) and len(client) <= 64):
        raise BadRecord("its client is not an address key")
    if data.get("origin") not in ORIGINS:
        raise BadRecord(f"origin {str(data.get('origin'))[:20]!r}: expected tab or rest")
    created, scene = data.get("created"), data.get("scene")
    if isinstance(created, bool) or not isinstance(created, int | float):
        raise BadRecord("no creation time")
    if not isinstance(scene, str) or not 0 < len(scene) <= MAX_SCENE_CHARS:
        raise BadRecord("no scene")
    params, loads = data.get("params"), data.get("loads")
    if not isinstance(params, dict):
        raise BadRecord("its params are not a table")
    if not isinstance(loads, list) or len(loads) > MAX_LOADS or not all(
            isinstance(x, dict) and isinstance(x.get("particle"), int)
            and isinstance(x.get("force"), list) for x in loads):
        raise BadRecord(f"its loads are not a list of at most {MAX_LOADS} "
                        "{particle, force} tables")
    return Record(sid, key, owner, client, data["origin"], float(created), scene, params, loads)


class SessionJournal:
    """The record files of one process's sessions in ``directory`` (made 0700 if missing).

    ``prefix``: the process's session-id prefix (``wK-``): a record of another id is
    skipped; ``max_bytes``: the largest record written or read."""

    def __init__(self, directory: str | Path, prefix: str,
                 max_bytes: int = MAX_RECORD_BYTES) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(self.dir, 0o700)  # a record holds its session's key
        self.prefix = prefix
        self.max_bytes = max_bytes

    @staticmethod
    def describe(sim) -> tuple[str, dict, list]:
        """(scene spec, parameters, loads) of a Simulation: what a record keeps of it. The
        parameters are :meth:`~tissue.simulation.Simulation.params` without the read-only
        ``step`` and the playback frame (a restored tissue starts from rest)."""
        params = sim.params()
        params.pop("step", None)
        params.get("playback", {}).pop("frame", None)
        return sim.scene.path or sim.scene.name, params, sim.loads()

    def path(self, sid: str) -> Path:
        return self.dir / f"{sid}.json"

    def write(self, record: Record) -> bool:
        """Replace ``record``'s file atomically; False (logged, the old record kept) when it
        would exceed ``max_bytes`` or cannot be written."""
        data = json.dumps(record.to_json(), separators=(",", ":")).encode()
        if len(data) > self.max_bytes:
            log.warning("journal record of session %s not written: %d bytes (at most %d)",
                        record.id, len(data), self.max_bytes)
            return False
        try:
            fd, tmp = tempfile.mkstemp(dir=self.dir, prefix=f".{record.id}.", suffix=".tmp")
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(data)
                # no fsync: the record must survive its process being killed, which the page
                # cache does; a machine crash ends the whole server anyway
                os.replace(tmp, self.path(record.id))
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
        except OSError as exc:
            log.warning("journal record of session %s not written: %s", record.id, exc)
            return False
        return True

    def remove(self, sid: str) -> None:
        try:
            self.path(sid).unlink(missing_ok=True)
        except OSError as exc:
            log.warning("journal record of session %s not removed: %s", sid, exc)

    def read(self) -> Iterator[Record]:
        """The valid records, newest file first; every other file (leftover temporary files
        included) is skipped with a log line naming it, and removed."""
        try:
            entries = sorted(self.dir.iterdir(), key=_mtime, reverse=True)
        except OSError as exc:
            log.error("session journal %s not readable: %s; no session restored", self.dir, exc)
            return
        for p in entries:
            try:
                rec = self._read_one(p)
            except BadRecord as exc:
                log.warning("journal record %s skipped and removed: %s", p.name, exc)
                self._drop(p)
                continue
            yield rec

    def _read_one(self, p: Path) -> Record:
        m = RECORD_RE.fullmatch(p.name)
        if m is None or not p.is_file() or p.is_symlink():
            raise BadRecord("not a record file")
        try:
            with open(p, "rb") as f:
                raw = f.read(self.max_bytes + 1)
        except OSError as exc:
            raise BadRecord(f"not readable ({exc.strerror or exc})") from None
        if len(raw) > self.max_bytes:
            raise BadRecord(f"over {self.max_bytes} bytes")
        try:
            data = json.loads(raw)
        except (ValueError, UnicodeDecodeError) as exc:
            raise BadRecord(f"not JSON ({exc})") from None
        return parse_record(data, m.group(1), self.prefix)

    @staticmethod
    def _drop(p: Path) -> None:
        try:
            if p.is_dir() and not p.is_symlink():
                return  # nothing this process writes; left for whoever made it
            p.unlink(missing_ok=True)
        except OSError as exc:
            log.warning("journal file %s not removed: %s", p.name, exc)


def _mtime(p: Path) -> float:
    try:
        return p.lstat().st_mtime
    except OSError:
        return 0.0
