"""What the viewer and the REST API share in one running server."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tissue.errors import ParameterError
from tissue_app.runtime.loop import SimulationLoop

TOKEN_ENV = "TISSUE_TOKEN"
ADMIN_TOKEN_ENV = "TISSUE_ADMIN_TOKEN"
#: a token file is one line; anything longer is not a token file
MAX_TOKEN_FILE_BYTES = 4096
TOKEN_HOWTO = "make one with: openssl rand -hex 16"
#: shortest token ``tissue serve`` accepts (``openssl rand -hex 16`` gives 32 characters)
MIN_TOKEN_CHARS = 16


def _token_file(path: str, flag: str) -> str:
    p = Path(path).expanduser()
    try:
        st = p.stat()
        if not p.is_file():
            raise ParameterError(f"{flag} {path}: not a regular file")
        if st.st_size > MAX_TOKEN_FILE_BYTES:
            raise ParameterError(f"{flag} {path}: {st.st_size} bytes; a token file holds one "
                                 "line")
        with open(p, "rb") as f:
            text = f.read(MAX_TOKEN_FILE_BYTES + 1).decode("utf-8")
    except OSError as exc:
        raise ParameterError(f"{flag} {path}: cannot read it ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise ParameterError(f"{flag} {path}: not UTF-8 text") from None
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if len(lines) != 1:
        raise ParameterError(f"{flag} {path}: expected one line (the token), found "
                             f"{len(lines)}")
    return lines[0]


def resolve_tokens(token: str | None = None, token_file: str | None = None,
                   admin_token: str | None = None,
                   admin_token_file: str | None = None) -> tuple[str | None, str | None]:
    """(class token, lecturer's admin token) from the flags, the token files, else
    ``$TISSUE_TOKEN`` / ``$TISSUE_ADMIN_TOKEN``. ParameterError naming the flag for a
    token under :data:`MIN_TOKEN_CHARS` characters, an admin token without
    a class token or equal to it, or a flag given twice (as a value and as a file)."""
    out = []
    for flag, value, file, env in (("--token", token, token_file, TOKEN_ENV),
                                   ("--admin-token", admin_token, admin_token_file,
                                    ADMIN_TOKEN_ENV)):
        if value and file:
            raise ParameterError(f"{flag} and {flag}-file: give one of them")
        where = flag if value else f"{flag}-file {file}" if file else f"${env}"
        value = value or (_token_file(file, f"{flag}-file") if file else None) or \
            os.environ.get(env) or None
        if value is not None and len(value) < MIN_TOKEN_CHARS:
            raise ParameterError(f"{where}: the token has {len(value)} characters; at least "
                                 f"{MIN_TOKEN_CHARS} are needed ({TOKEN_HOWTO})")
        if value is not None and any(c.isspace() or not c.isprintable() for c in value):
            raise ParameterError(f"{where}: a token has no spaces or control characters")
        out.append(value)
    token, admin = out
    if admin is not None and token is None:
        raise ParameterError("--admin-token needs a class token too (--token, --token-file or "
                             f"${TOKEN_ENV}): students use that one")
    if admin is not None and admin == token:
        raise ParameterError("--admin-token: must differ from the class token (the lecturer's "
                             "token opens every student's session)")
    return token, admin


@dataclass(frozen=True)
class Settings:
    """Server settings fixed at start-up.

    token: required by every request (REST, viewer page and websocket) when set
        (``--token``, ``--token-file`` or ``$TISSUE_TOKEN``); mandatory when binding a
        non-loopback host. admin_token: the lecturer's (every session; see
        :mod:`tissue_app.runtime.sessions`). behind_pool: a worker process of a ``--workers``
        server (its parent front is its only client). trusted_proxies: the reverse proxies
        whose ``X-Forwarded-For`` names the client (``--trusted-proxy``).
    data_dir: the only folder (besides the built-in scenes) the API may read
        scene and data files from; ``None`` means built-in scenes only.
    allowed_hosts: the ``Host`` values the front answers to
        (:func:`tissue_app.web.gateway.allowed_hosts`); ``None`` skips the check (in-process
        test clients only). port: the front's port.
    """

    host: str = "127.0.0.1"
    token: str | None = None
    admin_token: str | None = None
    behind_pool: bool = False
    trusted_proxies: tuple = ()
    data_dir: Path | None = None
    allowed_hosts: frozenset[str] | None = None
    port: int = 0


class ScreenshotBusy(RuntimeError):
    """A screenshot is already being rendered (the API answers 429)."""


@dataclass
class AppContext:
    """Handles the API needs: the session, settings, and how to build / render."""

    loop: SimulationLoop
    settings: Settings
    build_simulation: Callable[[str], object]  # scene spec -> Simulation (validated)
    screenshot_png: Callable[[int, int], bytes] | None = None
    #: every session of the process (a :class:`tissue_app.runtime.sessions.SessionManager`); None:
    #: only ``session`` (tests that build an API around one session).
    sessions: Any = None
    #: the worker processes of a ``--workers N`` private-mode server
    #: (:class:`tissue_app.runtime.workers.WorkerPool`); None: this process only.
    workers: Any = None
    #: class mode: the :class:`tissue_app.runtime.classroom.Classroom`; None: another mode
    classroom: Any = None
