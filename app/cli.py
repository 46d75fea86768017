"""The ``tissue`` command line.

Each subcommand is a small function that parses nothing itself and calls the
library (``tissue/``), the app modules or the instruments (``tissue_tools``),
imported lazily so that ``tissue --help`` and batch commands start fast and
never load the viewer stack they do not use; a command whose optional wing
(extra) is not installed exits 2 with one line naming the extra (:func:`load_wing`). User errors (:class:`tissue.errors.TissueError`) exit
with status 2 and a one-paragraph message, never a traceback.

Files: :mod:`tissue_app.file_args` says, per command, which arguments name files it
reads and which name files it writes; its :func:`check_output_paths` refuses, before any
work, an output that is an input (same path or inode), a symbolic link or not a regular
file. The writers write atomically (:mod:`tissue.data.files`).
"""

from __future__ import annotations

import os

# One BLAS thread: the per-frame products are tall and thin, and on these 2-core machines
# OpenBLAS's threads cost 7-40 ms per 256 x 256 surface instead of ~1 ms (measured, see
# docs/performance.md). Set before numpy loads; a user's own setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import difflib  # noqa: E402
import importlib  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402
from types import ModuleType  # noqa: E402

from tissue.errors import ParameterError, TissueError  # noqa: E402
from tissue_app.file_args import check_output_paths  # noqa: E402
from tissue_app.serve_settings import add_serve_arguments, settings_from_args  # noqa: E402

EXIT_USER_ERROR = 2


#: the optional wings: extra -> (what it is called, the third-party modules it installs that the
#: commands import lazily, deep inside; pyproject's extras, tests/test_packaging.py checks)
WINGS = {
    "app": ("the app", ("viser", "fastapi", "uvicorn", "playwright", "matplotlib")),
    "tools": ("the instruments", ("viser", "httpx", "psutil", "websockets", "msgspec", "zstandard",
                                  "matplotlib")),
    "studies": ("Dask", ("distributed",)),
}
FIRST_PARTY = ("tissue", "tissue_app", "tissue_tools")


class MissingExtra(Exception):
    """An optional wing is not installed: the one-line message says which extra to install."""


def load_wing(command: str, extra: str, module: str) -> ModuleType:
    """Import ``module`` for ``tissue COMMAND`` and check its wing ``extra`` is installed.

    A missing third-party module (at import, or among the wing's modules that the command
    imports later) raises :class:`MissingExtra` with one line, e.g. ``tissue bench needs
    the instruments: pip install 'tissue-sim[tools]'``; a missing first-party module is a
    real bug and propagates.
    """
    label, needs = WINGS[extra]
    try:
        mod = importlib.import_module(module)
        for name in needs:
            importlib.import_module(name)
    except ImportError as exc:
        if (exc.name or "").split(".")[0] in FIRST_PARTY or exc.name is None:
            raise
        raise MissingExtra(f"tissue {command} needs {label}: pip install 'tissue-sim[{extra}]'"
                           ) from exc
    return mod


def _print_json(obj: object) -> None:
    """One JSON line on stdout; a non-finite number is null, named in a warning on stderr."""
    from tissue.data.files import finite_json

    clean, bad = finite_json(obj)
    if bad:
        print(f"warning: {len(bad)} non-finite value(s) printed as null: {', '.join(bad[:5])}",
              file=sys.stderr)
    sys.stdout.write(json.dumps(clean, allow_nan=False) + "\n")
    sys.stdout.flush()


# --------------------------------------------------------------------- commands
def cmd_scenes(args: argparse.Namespace) -> int:
    from tissue.scene import builtin_scene_names, resolve_scene

    rows = []
    for name in builtin_scene_names():
        sc = resolve_scene(name)
        rows.append({"name": name, "title": sc.title, "description": sc.description})
    if args.json:
        _print_json(rows)
    else:
        width = max(len(r["name"]) for r in rows)
        for r in rows:
            print(f"{r['name']:<{width}}  {r['title']}")
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    from tissue.experiments import load_experiment

    module = load_experiment(args.name)
    options = {}
    if args.physics:
        from tissue.experiments.config import coefficients_line, scene_coefficients

        options["physics"] = coeffs = scene_coefficients(args.physics)
        if not args.json:
            print(f"coefficients from {args.physics}: {coefficients_line(coeffs)}")
    result = module.run(**options)
    if args.plot:
        if not hasattr(module, "plot"):
            raise TissueError(f"experiment {args.name.upper()} has no plot")
        load_wing("experiment --plot", "app", "matplotlib")
        from tissue.data.files import atomic_output

        with atomic_output(args.plot) as tmp:
            module.plot(result, str(tmp))
    if args.json:
        _print_json(result)
    else:
        print(module.summary(result))  # every experiment has one (tests/app/test_cli.py)
        if args.plot:
            print(f"plot written to {args.plot}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from tissue.batch import NOTHING_TO_DO, run_batch

    if args.protocol:
        return _run_protocol(args)
    if args.out:
        raise ParameterError("--out: only with --protocol (a run writes no file otherwise)")

    result = run_batch(
        args.scene,
        steps=args.steps,
        until_equilibrium=args.until_equilibrium,
        tol=args.tol,
        max_steps=args.max_steps,
        progress=not args.json and sys.stderr.isatty() or args.progress,
    )
    if result.get("steps") == 0:
        print(f"tissue run: warning: {args.scene}: {NOTHING_TO_DO}", file=sys.stderr)
    if args.json:
        _print_json(result)
    else:
        for key in ("scene", "steps", "time", "residual", "converged", "wall_seconds"):
            if key in result:
                print(f"{key:>14}: {result[key]}")
    if args.until_equilibrium and not result.get("converged"):
        print(f"tissue run: {args.scene}: not at equilibrium after {result.get('steps')} steps "
              f"(residual {result.get('residual')}, --tol {args.tol:g}): raise --max-steps, or "
              "lower dt / raise damping if it diverged", file=sys.stderr)
        return 1
    return 0


def _run_protocol(args: argparse.Namespace) -> int:
    from tissue.calibration.report import protocol_main

    return protocol_main(args.scene, args.protocol, args.out, noise=args.noise, seed=args.seed,
                         sigma=args.sigma)


def cmd_export(args: argparse.Namespace) -> int:
    from tissue.batch import export_scene

    for path in export_scene(args.scene, args.out, frame=args.frame, steps=args.steps):
        print(f"wrote {path}")
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    serve = load_wing("serve", "app", "tissue_app.server").serve

    return serve(args.scene, settings_from_args(args))


def cmd_screenshot(args: argparse.Namespace) -> int:
    screenshot_scene = load_wing("screenshot", "app", "tissue_app.rendering.shots").screenshot_scene
    # viser prints to stdout on its own ("(viser) Server stopped", from its server thread,
    # which stop() joins): the command's output is its "wrote" lines, so stdout is held.
    timings: dict[str, float] = {}
    with contextlib.redirect_stdout(io.StringIO()):
        paths = screenshot_scene(
            args.scene,
            args.out,
            width=args.width,
            height=args.height,
            frame=args.frame,
            frames=args.frames,
            view=args.view,
            base=not args.no_base,
            timings=timings,
        )
    for path in paths:
        print(f"wrote {path}")
    if args.timings:
        _print_timings(timings)
    return 0


def _process_age_s() -> float | None:
    """Seconds since this process started (Linux /proc), None elsewhere."""
    try:
        with open("/proc/self/stat") as f:
            ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None
    return uptime - ticks / os.sysconf("SC_CLK_TCK")


def _print_timings(timings: dict[str, float]) -> None:
    """``--timings``: one JSON object on stderr, seconds per phase (see
    ``tissue_app.rendering.shots.Screenshotter.timings``) plus ``total`` since the process started
    (Python's own start and the imports included)."""
    out = {k: round(v, 3) for k, v in timings.items()}
    age = _process_age_s()
    if age is not None:
        out["total"] = round(age, 3)
    print(json.dumps(out), file=sys.stderr)


def _frame_list(text: str) -> list[int]:
    try:
        frames = [int(k) for k in text.split(",") if k.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected frame numbers separated by commas, e.g. 10,20,30") from None
    if not frames:
        raise argparse.ArgumentTypeError(f"{text!r}: expected at least one frame")
    return frames


def cmd_bench(args: argparse.Namespace) -> int:
    bench_main = load_wing("bench", "tools", "tissue_tools.bench").main
    return bench_main(quick=args.quick, json_path=args.json, plot_dir=args.plot,
                      stability=args.stability, peers=args.peers)


def cmd_accuracy(args: argparse.Namespace) -> int:
    accuracy_main = load_wing("accuracy", "tools", "tissue_tools.accuracy").main
    if args.scheduler != "serial":
        load_wing(f"accuracy --scheduler {args.scheduler}", "studies", "distributed")
    return accuracy_main(json_path=args.json, plot_path=args.plot, quick=args.quick,
                         scheduler=None if args.scheduler == "local" else args.scheduler)


def cmd_load(args: argparse.Namespace) -> int:
    if args.mode == "private":
        capacity_main = load_wing("load", "tools", "tissue_tools.capacity").main
        return capacity_main(clients=args.clients, minutes=args.minutes, seconds=args.seconds,
                             scene=args.scene, json_path=args.json, sample_s=args.sample,
                             sweep=args.sweep, workers=args.workers, dragging=args.dragging,
                             page_beat=not args.stream_all)
    load_main = load_wing("load", "tools", "tissue_tools.load").main
    return load_main(minutes=args.minutes, seconds=args.seconds, clients=args.clients,
                     rest_hz=args.rest_hz, scene=args.scene, json_path=args.json,
                     sample_s=args.sample)


def cmd_soak(args: argparse.Namespace) -> int:
    soak_main = load_wing("soak", "tools", "tissue_tools.soak").main
    return soak_main(minutes=args.minutes, seconds=args.seconds, seed=args.seed, tol=args.tol,
                     settle_s=args.settle, scene=args.scene, json_path=args.json,
                     sample_s=args.sample)


def _study_wings(command: str, args: argparse.Namespace) -> None:
    """Check the extras a study command will need before it starts working."""
    if args.scheduler != "serial":
        load_wing(f"{command} --scheduler {args.scheduler or 'local'}", "studies", "distributed")
    if args.plot:
        load_wing(f"{command} --plot", "app", "matplotlib")


def cmd_calibrate(args: argparse.Namespace) -> int:
    from tissue.calibration.report import main as calibrate_main

    _study_wings("calibrate", args)

    return calibrate_main(args.measurement, args.scene, args.fit, starts=args.starts,
                          seed=args.seed, scheduler=args.scheduler, json_path=args.json,
                          plot_path=args.plot, out=args.out, gradient=args.gradient,
                          scale=args.scale, loss=args.loss, f_scale=args.loss_scale,
                          profile=args.profile)


def cmd_sweep(args: argparse.Namespace) -> int:
    from tissue.studies.sweep import main as sweep_main

    _study_wings("sweep", args)

    metrics = [m for spec in args.metric or [] for m in spec.split(",") if m]
    return sweep_main(args.scene, args.vary, metrics=metrics or None, scheduler=args.scheduler,
                      json_path=args.json, csv_path=args.csv, plot_path=args.plot,
                      tol=args.tol, max_steps=args.max_steps, workers=args.workers)


# ----------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tissue",
        description="Heart soft-tissue simulator: Bezier surfaces through measured points, "
        "a mass-spring model, a browser viewer (viser) and a REST API.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    commands: dict[str, argparse.ArgumentParser] = {}
    parser.set_defaults(commands=commands)

    def add(name: str, func: Callable[[argparse.Namespace], int], help_: str):
        p = commands[name] = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(func=func)
        return p

    p = add("serve", cmd_serve, "run the viewer and the REST API (one port)")
    add_serve_arguments(p)

    p = add("screenshot", cmd_screenshot, "render a scene in headless Chromium to a PNG")
    p.add_argument("--scene", default="heart")
    p.add_argument("--out", required=True, help="output PNG path")
    p.add_argument("--width", type=int, default=1280)
    p.add_argument("--height", type=int, default=800)
    p.add_argument("--frame", type=int, default=0, help="data frame to show")
    p.add_argument("--frames", type=_frame_list, default=None,
                   help="several frames from one browser, e.g. 10,20,30: writes OUT_10.png ...")
    p.add_argument("--view", choices=["front", "top", "side"], default="front")
    p.add_argument("--no-base", action="store_true", help="base surface off")
    p.add_argument("--timings", action="store_true",
                   help="print where the time went (JSON, seconds per phase) to stderr")

    p = add("scenes", cmd_scenes, "list the built-in scenes")
    p.add_argument("--json", action="store_true")

    p = add("run", cmd_run, "run a scene in batch (no browser)")
    p.add_argument("scene")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--steps", type=int, help="number of physics steps")
    g.add_argument("--until-equilibrium", action="store_true", help="run until the residual < tol")
    g.add_argument("--protocol", metavar="PROTOCOL.json",
                   help="run a load protocol (phases of loads, sample times; docs/calibration.md)"
                        " and write the positions as a measurement file (--out)")
    p.add_argument("--tol", type=float, default=1e-6, help="residual force tolerance")
    p.add_argument("--max-steps", type=int, default=1_000_000)
    p.add_argument("--out", metavar="MEASUREMENT.json",
                   help="with --protocol: the measurement file to write ('-': stdout)")
    p.add_argument("--noise", type=float, default=0.0,
                   help="with --protocol: Gaussian noise added to each coordinate (length)")
    p.add_argument("--sigma", type=float, help="with --protocol: the sigma written to --out")
    p.add_argument("--seed", type=int, default=0, help="with --protocol: the noise's seed")
    p.add_argument("--json", action="store_true")
    p.add_argument("--progress", action="store_true", help="force the progress bar")

    p = add("export", cmd_export, "export a scene's surface to GLB / OBJ / PLY / STL")
    p.add_argument("scene")
    p.add_argument("--out", required=True, help="output file; the format follows the suffix")
    p.add_argument("--frame", type=int, default=0)
    p.add_argument("--steps", type=int, default=0, help="physics steps to run before exporting")

    p = add("experiment", cmd_experiment, "run one of the article's experiments E1..E7")
    p.add_argument("name", help="E1 .. E7")
    p.add_argument("--physics", metavar="SCENE.toml",
                   help="run with the coefficients of this scene (springs, virtual springs, "
                   "mass, damping; e.g. a fitted scene from calibrate --out), the experiment's "
                   "own lattice, fixed points and step kept")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="FILE.png", help="draw the experiment's figure")

    p = add("bench", cmd_bench, "benchmarks (JSON output)")
    p.add_argument("--quick", action="store_true", help="small sizes, under a minute")
    p.add_argument("--json", metavar="FILE", help="write the JSON here (default: stdout)")
    p.add_argument("--plot", metavar="DIR", help="write plots to this folder")
    p.add_argument("--stability", action="store_true", help="run the full stability matrix")
    p.add_argument("--peers", action="store_true",
                   help="also step the same lattice with NumPy, numba, Warp-CPU, Taichi-CPU (extra [bench])")

    p = add("accuracy", cmd_accuracy, "error-vs-cost fronts of the integrators")
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--plot", metavar="FILE.png")
    p.add_argument("--scheduler", default="serial",
                   help="serial (default: every run timed alone), local (a Dask LocalCluster, "
                        "one scene per worker) or tcp://host:8786")
    p.add_argument("--quick", action="store_true")

    p = add("calibrate", cmd_calibrate, "fit physics parameters to a measurement file")
    p.add_argument("measurement", help="measurement JSON (docs/measurement.schema.json)")
    p.add_argument("--scene", required=True, help="built-in scene name or scene .toml")
    p.add_argument("--fit", action="append", required=True, metavar="P[,P...]",
                   help="parameters, e.g. structural.k,bending.k,virtual.creep "
                        "(bounds: structural.k=0.1:100)")
    p.add_argument("--starts", type=int, default=1, help="multi-start: initial guesses")
    p.add_argument("--seed", type=int, default=0, help="seed of the multi-start guesses")
    p.add_argument("--scheduler", default="serial",
                   help="serial (default), local (a Dask LocalCluster) or tcp://host:8786")
    p.add_argument("--gradient", choices=["ift", "fd"], default="ift",
                   help="equilibrium gradients: implicit function theorem or finite differences")
    p.add_argument("--scale", choices=["log", "linear"], default="log",
                   help="fit parameters bounded below by 0 as log p (default) or as p")
    p.add_argument("--loss", choices=["linear", "soft_l1", "huber"], default="linear",
                   help="robust loss: soft_l1 / huber count residuals beyond --loss-scale less")
    p.add_argument("--loss-scale", type=float, default=3.0, metavar="F",
                   help="where the robust loss starts, in sigmas (or length without sigma)")
    p.add_argument("--profile", action="store_true",
                   help="also profile-likelihood 95 %% intervals (a refit per point: ~2 x 15 "
                        "refits per parameter)")
    p.add_argument("--json", metavar="FILE", help="write the report here ('-': stdout)")
    p.add_argument("--plot", metavar="FILE.png", help="measured vs fitted positions, residuals")
    p.add_argument("--out", metavar="FITTED.toml", help="write the scene with the fitted values")

    p = add("sweep", cmd_sweep, "parameter study over varied scene fields (Dask)")
    p.add_argument("scene")
    p.add_argument("--vary", action="append", required=True, metavar="FIELD=SPEC",
                   help="physics.structural.k=10:100:10 (stop included) or "
                        "physics.integrator=symplectic,verlet")
    p.add_argument("--metric", action="append", metavar="M[,M...]",
                   help="equilibrium_error, wall_time, max_displacement, steps, converged")
    p.add_argument("--scheduler", default=None,
                   help="Dask scheduler address (default: an embedded LocalCluster; "
                        "'serial' runs in this process)")
    p.add_argument("--workers", type=int, default=None, help="LocalCluster workers (default: cores)")
    p.add_argument("--tol", type=float, default=1e-6, help="equilibrium tolerance (force)")
    p.add_argument("--max-steps", type=int, default=100_000)
    p.add_argument("--json", metavar="FILE", help="write the results here (and a CSV beside it)")
    p.add_argument("--csv", metavar="FILE", help="write the results as CSV")
    p.add_argument("--plot", metavar="FILE.png")

    p = add("load", cmd_load, "load test: viewer clients + REST polling against a fresh server")
    p.add_argument("--minutes", type=float, default=5.0, help="duration (default 5)")
    p.add_argument("--seconds", type=float, default=None, help="duration in seconds (overrides)")
    p.add_argument("--clients", type=int, default=10, help="websocket viewer clients (default 10)")
    p.add_argument("--rest-hz", type=float, default=20.0, help="GET /api/state rate (default 20)")
    p.add_argument("--scene", default="heart")
    p.add_argument("--sample", type=float, default=5.0, help="RSS sampling period, s")
    p.add_argument("--json", metavar="FILE", help="write the JSON report here ('-': stdout)")
    p.add_argument("--mode", choices=["shared", "private"], default="shared",
                   help="private: every client its own session, each dragging its own tissue "
                   "(capacity: per-client updates/s, per-session frame time, CPU, RSS)")
    p.add_argument("--sweep", metavar="N,N,...", default=None,
                   help="private mode: one fresh server per client count; prints the table")
    p.add_argument("--workers", default="auto", metavar="N|auto",
                   help="private mode: the server's --workers (default auto: one per core)")
    p.add_argument("--dragging", default=None, metavar="K|A/B|all",
                   help="private mode: how many clients drag (a count, or a fraction of each "
                   "run's clients such as 1/3; default all); the others watch")
    p.add_argument("--stream-all", action="store_true",
                   help="private mode: the tabs do not play the beat of a tissue at rest "
                   "themselves, as a browser does: every frame is streamed to them")

    p = add("soak", cmd_soak, "soak test: random drags and releases on the beating scene")
    p.add_argument("--minutes", type=float, default=30.0, help="duration (default 30)")
    p.add_argument("--seconds", type=float, default=None, help="duration in seconds (overrides)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the drags")
    p.add_argument("--tol", type=float, default=0.01,
                   help="deviation from rest that counts as settled (data units, default 0.01)")
    p.add_argument("--settle", type=float, default=5.0, help="seconds a release may take")
    p.add_argument("--scene", default="heart")
    p.add_argument("--sample", type=float, default=10.0, help="RSS sampling period, s")
    p.add_argument("--json", metavar="FILE", help="write the JSON report here ('-': stdout)")
    return parser


def refuse_unknown_options(parser: argparse.ArgumentParser, argv: list[str]) -> None:
    """Exit 2 naming the first option the command does not know (and the nearest one it
    does), before argparse would complain about a missing required option instead."""
    commands: dict[str, argparse.ArgumentParser] = parser.get_default("commands")
    at = next((i for i, tok in enumerate(argv) if tok in commands), None)
    if at is None:
        return
    sub = commands[argv[at]]
    known = [o for a in sub._actions for o in a.option_strings]
    for tok in argv[at + 1:]:
        if tok == "--":
            return
        name = tok.split("=", 1)[0]
        if not name.startswith("--") or name in known:
            continue
        if sum(o.startswith(name) for o in known) == 1:  # argparse's unique abbreviation
            continue
        near = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
        sub.error(f"unknown option {name}" + (f" (did you mean {near[0]}?)" if near else ""))


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        refuse_unknown_options(parser, sys.argv[1:] if argv is None else list(argv))
        args = parser.parse_args(argv)  # (--help into a closed pipe raises here)
        check_output_paths(args)
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, inside the handler, not at exit
        return code
    except TissueError as exc:
        print(f"tissue: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except MissingExtra as exc:
        print(exc, file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # ``tissue ... | head`` closed our stdout: stop quietly (no traceback, also not at the
        # interpreter's final flush, hence stdout onto /dev/null), like other Unix tools.
        _silence_stdout()
        return 141  # 128 + SIGPIPE, what a shell reports for a tool killed by the signal


def _silence_stdout() -> None:
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout already closed or not a real file
        pass
    finally:
        os.close(devnull)


if __name__ == "__main__":
    sys.exit(main())
