"""What the viewer and the REST API share in one running server."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tissue_app.session import SimulationSession

TOKEN_ENV = "TISSUE_TOKEN"


@dataclass(frozen=True)
class Settings:
    """Server settings fixed at start-up.

    token: required by every request (REST, viewer page and websocket) when set
        (``--token`` or ``$TISSUE_TOKEN``); mandatory when binding a non-loopback host.
    data_dir: the only folder (besides the built-in scenes) the API may read
        scene and data files from; ``None`` means built-in scenes only.
    allowed_hosts: the ``Host`` values the front answers to
        (:func:`tissue_app.front.allowed_hosts`); ``None`` skips the check (in-process
        test clients only). port: the front's port.
    """

    host: str = "127.0.0.1"
    token: str | None = None
    data_dir: Path | None = None
    allowed_hosts: frozenset[str] | None = None
    port: int = 0

    @staticmethod
    def token_from(flag: str | None) -> str | None:
        return flag or os.environ.get(TOKEN_ENV) or None


class ScreenshotBusy(RuntimeError):
    """A screenshot is already being rendered (the API answers 429)."""


@dataclass
class AppContext:
    """Handles the API needs: the session, settings, and how to build / render."""

    session: SimulationSession
    settings: Settings
    build_simulation: Callable[[str], object]  # scene spec -> Simulation (validated)
    screenshot_png: Callable[[int, int], bytes] | None = None
    #: every session of the process (a :class:`tissue_app.sessions.SessionManager`); None:
    #: only ``session`` (tests that build an API around one session).
    sessions: Any = None
    #: the worker processes of a ``--workers N`` private-mode server
    #: (:class:`tissue_app.workers.WorkerPool`); None: this process only.
    workers: Any = None
