"""``tissue serve``'s settings: every option with its one default, read by the CLI (its flags,
:func:`add_serve_arguments`, and their values, :func:`settings_from_args`),
:func:`tissue_app.server.serve` and :class:`tissue_app.server.TissueServer`."""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass

from tissue.names import SERVE_MODES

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


def _workers_arg(text: str) -> int | None:
    """``--workers``: a count, or ``auto`` (None: one per core in private mode)."""
    if text == "auto":
        return None
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number or auto") from None


def add_serve_arguments(p: argparse.ArgumentParser) -> None:
    """``tissue serve``'s flags, their defaults from :data:`DEFAULTS`."""
    p.add_argument("--scene", default="heart", help="built-in scene name, scene .toml or data file")
    p.add_argument("--host", default=DEFAULTS.host, help="bind address (default %(default)s)")
    p.add_argument("--port", type=int, default=DEFAULTS.port,
                   help="port of the viewer and the REST API (default %(default)s)")
    p.add_argument("--api-port", type=int, default=None,
                   help="deprecated and ignored: the API is served on --port under /api")
    p.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                   help="also answer to this Host name (e.g. the name a reverse proxy "
                        "forwards; repeatable). Other names are refused (DNS rebinding)")
    p.add_argument("--headless", action="store_true", help="never open a browser or read stdin")
    p.add_argument("--token", default=None,
                   help="the class token every request needs (>= 16 characters; the browser "
                        "opens /?token=T once); mandatory with a non-loopback --host. Prefer "
                        "$TISSUE_TOKEN or --token-file: a flag shows in ps")
    p.add_argument("--token-file", default=None, metavar="FILE",
                   help="read the class token from FILE (one line)")
    p.add_argument("--admin-token", default=None,
                   help="the lecturer's token: lists, reads and ends every session (env "
                        "TISSUE_ADMIN_TOKEN; prefer it or --admin-token-file)")
    p.add_argument("--admin-token-file", default=None, metavar="FILE",
                   help="read the lecturer's token from FILE (one line)")
    p.add_argument("--connections-per-client", type=int, default=DEFAULTS.connections_per_client, metavar="N",
                   help="open connections one client address may hold (default %(default)s; a "
                        "--trusted-proxy is exempt)")
    p.add_argument("--trusted-proxy", action="append", default=[], metavar="ADDR[/BITS]",
                   help="a reverse proxy in front of this server (repeatable): its "
                        "X-Forwarded-For names the client, for the per-client bounds")
    p.add_argument("--sessions-per-client", type=int, default=DEFAULTS.sessions_per_client, metavar="N",
                   help="live sessions (tabs and REST) one client address may make per "
                        "process (default %(default)s)")
    p.add_argument("--data-dir", default=None,
                   help="folder the API may load scene/data files from (default: none)")
    p.add_argument("--mode", choices=list(SERVE_MODES), default=None,
                   help="shared: one tissue for every browser (the projector); private: a "
                   "tissue per browser tab; class: every student's tab watches the "
                   "lecturer's tissue until it takes its own (needs --token and "
                   "--admin-token; one process) (default: the scene's [serve] mode, else "
                   "shared)")
    p.add_argument("--max-sessions", type=int, default=DEFAULTS.max_sessions,
                   help="most sessions (tissues) this process runs (tabs and REST sessions); "
                   "a tab beyond it is told the class is full (default %(default)s: 4 tabs at >= 30 "
                   "updates/s; docs/classroom.md)")
    p.add_argument("--idle-minutes", type=float, default=DEFAULTS.idle_minutes,
                   help="release a session with no tab and no REST use for this long "
                   "(default %(default)s; fractions allowed)")
    p.add_argument("--workers", type=_workers_arg, default=None, metavar="N|auto",
                   help="private mode: processes holding the sessions, behind the one port "
                   "(default auto: one per core; each holds --max-sessions)")
    p.add_argument("--session-prefix", default="", help=argparse.SUPPRESS)  # a worker's "wK-"
    p.add_argument("--behind-pool", action="store_true", help=argparse.SUPPRESS)  # a worker
    p.add_argument("--journal-dir", default=None, help=argparse.SUPPRESS)  # a worker's records


def settings_from_args(args: argparse.Namespace) -> ServeSettings:
    """The settings of parsed ``tissue serve`` flags (:func:`add_serve_arguments`)."""
    return DEFAULTS.replace(  # unset flags keep the default
        host=args.host, port=args.port, api_port=args.api_port, headless=args.headless,
        token=args.token, token_file=args.token_file, admin_token=args.admin_token,
        admin_token_file=args.admin_token_file, data_dir=args.data_dir,
        allow_hosts=tuple(args.allow_host), mode=args.mode, max_sessions=args.max_sessions,
        idle_minutes=args.idle_minutes, workers=args.workers,
        session_prefix=args.session_prefix,
        connections_per_client=args.connections_per_client,
        sessions_per_client=args.sessions_per_client,
        trusted_proxies=tuple(args.trusted_proxy), behind_pool=args.behind_pool,
        journal_dir=args.journal_dir)
