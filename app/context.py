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

    token: required by every state-changing REST call when set (``--token`` or
        ``$TISSUE_TOKEN``); mandatory when binding a non-loopback host.
    data_dir: the only folder (besides the built-in scenes) the API may read
        scene and data files from; ``None`` means built-in scenes only.
    """

    host: str = "127.0.0.1"
    token: str | None = None
    data_dir: Path | None = None
    viewer_origin: str | None = None

    @staticmethod
    def token_from(flag: str | None) -> str | None:
        return flag or os.environ.get(TOKEN_ENV) or None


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
