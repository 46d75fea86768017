"""``tissue serve``'s settings: every option with its one default, read by the CLI (its flags'
defaults), :func:`tissue_app.server.serve` and :class:`tissue_app.server.TissueServer`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

#: ``--max-sessions`` default, per process: 4 tabs (private mode's hidden default session is
#: not counted). A process with a core of its own holds 4 dragging tabs at >= 30 mesh updates/s (docs/classroom.md:
#: 8 on 2 cores with ``--workers 2``; one process alone is bound by Python's GIL at ~1.2
#: cores and holds 3); more tabs: more processes (``--workers``, deploy/).
DEFAULT_MAX_SESSIONS = 4
#: ``--sessions-per-client`` default: live sessions one client address may make per process
SESSIONS_PER_CLIENT = 4
#: ``--idle-minutes`` default: a session without a tab or REST use this long is released
IDLE_MINUTES = 5.0
#: default open connections per client address: a browser opens <= 6 per host plus one
#: websocket per tab, so a student with several tabs stays far below it
PER_CLIENT = 32


@dataclass(frozen=True)
class ServeSettings:
    """One server's options (the CLI's flags of the same names; checked by TissueServer).

    mode None: the scene file's ``[serve] mode``, else shared; workers None: one per core in
    private mode, else 1; session_prefix / behind_pool / journal_dir: set by a worker pool
    for its children (:mod:`tissue_app.runtime.workers`; journal_dir: where a child records
    its sessions, :mod:`tissue_app.runtime.journal`)."""

    host: str = "127.0.0.1"
    port: int = 8080
    api_port: int | None = None
    headless: bool = False
    token: str | None = None
    token_file: str | None = None
    admin_token: str | None = None
    admin_token_file: str | None = None
    data_dir: str | None = None
    allow_hosts: tuple[str, ...] = ()
    mode: str | None = None
    max_sessions: int = DEFAULT_MAX_SESSIONS
    idle_minutes: float = IDLE_MINUTES
    workers: int | None = None
    session_prefix: str = ""
    connections_per_client: int = PER_CLIENT
    sessions_per_client: int = SESSIONS_PER_CLIENT
    trusted_proxies: tuple[str, ...] = ()
    behind_pool: bool = False
    journal_dir: str | None = None

    def replace(self, **changes) -> ServeSettings:
        """A copy with ``changes`` (None values keep this one's, so optional flags compose)."""
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})


DEFAULTS = ServeSettings()
