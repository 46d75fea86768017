"""Scenes for the tests that start real servers."""

from __future__ import annotations

from pathlib import Path

from tissue.scene import builtin_scene_path


def still_heart(folder: Path) -> Path:
    """A copy of the heart scene in ``folder`` that does not play (paused: nothing beats, so
    many sessions stay cheap); returns its path."""
    scene = Path(folder) / "heart-still.toml"
    scene.write_text(builtin_scene_path("heart").read_text().replace(
        'name = "heart"', 'name = "heart-still"') + "\n[playback]\nplaying = false\n")
    return scene
