"""Which arguments of each ``tissue`` command name files it reads and which it writes.

:data:`FILE_ROLES` is the one place that knows it; :func:`check_output_paths` (called by
:func:`tissue_app.cli.main` before any work) refuses every output that could not be written
safely: a missing folder, a folder, a symbolic link (refused, never followed: its target
stays untouched), a device or FIFO, two outputs naming one file, and an output that is a
file the command reads (the same resolved path or the same inode, hard links included),
derived names (the CSV beside ``--json``, an OBJ's texture) included. The writers
themselves write atomically (:mod:`tissue.data.files`), so a link appearing after the check
is replaced, not followed.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from tissue.errors import ParameterError, TissueError

__all__ = ["FILE_ROLES", "FileRoles", "check_output_paths"]


@dataclass(frozen=True)
class FileRoles:
    """Which arguments of a command name files it reads and which name files it writes.

    inputs: options naming a file read as it is; scenes: options naming a scene (a built-in
    name, a .toml or a data file), expanded to every file the scene names
    (:func:`tissue.studies.scenes.scene_input_files`); outputs: options naming a file written
    (``-`` = stdout); derived: further files written, named from the arguments (a CSV beside
    the JSON, an OBJ's texture), as (label, path)."""

    inputs: tuple[str, ...] = ()
    scenes: tuple[str, ...] = ()
    outputs: tuple[str, ...] = ()
    derived: Callable[[argparse.Namespace], list[tuple[str, str]]] | None = None


def _sweep_files(args: argparse.Namespace) -> list[tuple[str, str]]:
    from tissue.studies.sweep import csv_output

    path = csv_output(args.json, args.csv)
    return [(f"{path} (the CSV beside --json {args.json})", path)] if path and not args.csv else []


def _calibrate_files(args: argparse.Namespace) -> list[tuple[str, str]]:
    from tissue.calibration.report import fitted_data_path

    if not args.out:
        return []
    path = str(fitted_data_path(args.out))
    return [(f"{path} (the rest frame beside --out {args.out})", path)]


def _export_files(args: argparse.Namespace) -> list[tuple[str, str]]:
    from tissue.export import export_files

    return [(f"{p} (written beside --out {args.out})", str(p)) for p in export_files(args.out)[1:]]


def _screenshot_files(args: argparse.Namespace) -> list[tuple[str, str]]:
    from tissue_app.rendering.shots import (
        frame_paths,  # (no third-party import at its module level)
    )

    if not args.frames or len(args.frames) < 2:
        return []
    return [(f"{p} (--out {args.out}, frame {k})", str(p))
            for k, p in zip(args.frames, frame_paths(args.out, args.frames), strict=True)]


#: every command's files (a test checks each subcommand has its entry and each name is an
#: option of it); ``bench --plot DIR`` names a folder the command creates, not a file
FILE_ROLES: dict[str, FileRoles] = {
    "serve": FileRoles(scenes=("scene",)),
    "screenshot": FileRoles(scenes=("scene",), outputs=("out",), derived=_screenshot_files),
    "scenes": FileRoles(),
    "run": FileRoles(inputs=("protocol",), scenes=("scene",), outputs=("out",)),
    "export": FileRoles(scenes=("scene",), outputs=("out",), derived=_export_files),
    "experiment": FileRoles(outputs=("plot",)),
    "bench": FileRoles(outputs=("json",)),
    "accuracy": FileRoles(outputs=("json", "plot")),
    "calibrate": FileRoles(inputs=("measurement",), scenes=("scene",),
                           outputs=("json", "plot", "out"), derived=_calibrate_files),
    "sweep": FileRoles(scenes=("scene",), outputs=("json", "csv", "plot"),
                       derived=_sweep_files),
    "load": FileRoles(scenes=("scene",), outputs=("json",)),
    "soak": FileRoles(scenes=("scene",), outputs=("json",)),
}


def _scene_inputs(label: str, spec: str) -> list[tuple[str, Path]]:
    """The files scene ``spec`` names; just ``spec`` when it does not load (the command then
    reports why, in its own words)."""
    from tissue.scene import resolve_scene
    from tissue.studies.scenes import scene_input_files

    try:
        scene = resolve_scene(spec)
    except TissueError:
        return [(f"{label} {spec}", Path(spec).expanduser())]
    return [(f"{label} {spec}" if field == "scene" else f"{path} ({field} of {label} {spec})",
             path) for field, path in scene_input_files(scene)]


def _same_file(a: Path, b: Path) -> bool:
    """The same file: one resolved path, or one inode (a hard link, a bind mount)."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        sa, sb = os.stat(a), os.stat(b)
    except OSError:
        return False
    return (sa.st_dev, sa.st_ino) == (sb.st_dev, sb.st_ino)


def check_output_paths(args: argparse.Namespace) -> None:
    """Refuse, before any work, every output file the command could not write safely.

    From :data:`FILE_ROLES`: an output whose folder does not exist, that is a folder, a
    symbolic link (refused, never followed: its target stays untouched) or another
    non-regular file (a device, a FIFO); two outputs naming one file; and an output that is
    a file the command reads (same resolved path or same inode, hard links included;
    derived names such as the CSV beside ``--json`` too). ParameterError naming both.
    """
    roles = FILE_ROLES.get(args.command, FileRoles())
    outputs = [(f"--{opt}", getattr(args, opt)) for opt in roles.outputs]
    outputs = [(f"{label} {val}", val) for label, val in outputs
               if isinstance(val, str) and val != "-"]
    if roles.derived is not None:
        outputs += roles.derived(args)
    if not outputs:
        return
    for label, val in outputs:
        path = Path(val).expanduser()
        if not path.parent.is_dir():
            raise ParameterError(f"{label}: folder {path.parent} does not exist")
        if path.is_symlink():
            raise ParameterError(f"{label}: is a symbolic link (to {os.readlink(path)}): "
                                 "refusing to write through it; remove it or choose another "
                                 "name")
        if path.is_dir():
            raise ParameterError(f"{label}: is a folder, expected a file name")
        if path.exists() and not path.is_file():
            from tissue.data.files import file_kind

            raise ParameterError(f"{label}: is {file_kind(path.stat().st_mode)}, not a regular "
                                 "file: choose another output name")
    for i, (label, val) in enumerate(outputs):
        for other, oval in outputs[i + 1:]:
            if _same_file(Path(val).expanduser(), Path(oval).expanduser()):
                raise ParameterError(f"{label} and {other} name the same file: choose "
                                     "different output names")
    inputs: list[tuple[str, Path]] = []
    for dest in roles.inputs:
        val = getattr(args, dest, None)
        if isinstance(val, str):
            inputs.append((f"the {dest} {val}", Path(val).expanduser()))
    for dest in roles.scenes:
        val = getattr(args, dest, None)
        if isinstance(val, str):
            inputs += _scene_inputs(f"the {dest}", val)
    for label, val in outputs:
        for in_label, in_path in inputs:
            if _same_file(Path(val).expanduser(), in_path):
                raise ParameterError(f"{label} would overwrite {in_label}, a file this command "
                                     "reads: choose another output name")
