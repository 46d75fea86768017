"""Soak test: the beating heart served for a long time under random drags and releases.

``tissue soak [--minutes 30] [--seed 0] [--tol 0.01] [--settle 5] [--scene heart] [--json FILE]``

Starts ``tissue serve --headless`` as a child process on free 127.0.0.1 ports
(the scene beats: playback on), connects one websocket viewer client that
speaks viser's protocol (:class:`tissue_tools.load.ViewerClient`, decoding every
message it receives), and repeats until the time is up:

1. pick a random interior particle (never on the border, never a fixed one)
   from ``GET /api/state`` and press on it: a viser drag ``start`` at its
   current position with a pointer ``U(0.1, 0.4)`` lattice diagonals away in
   a random direction;
2. hold it ``U(0.5, 1.5)`` s, moving the pointer a little (``update`` at
   30 Hz), and record the largest deviation from rest (proves the drag pulls);
3. release: a drag ``end`` (80 %), or the client drops its TCP connection
   mid-drag without a word (20 %: a crashed browser; a new client connects
   afterwards);
4. poll ``GET /api/state`` at 20 Hz until ``max |x - x_rest| < tol`` (data
   units, mm for the sample) or ``--settle`` seconds pass (a failure), and
   until the physics is skipped again (exactly at rest);
5. idle ``U(0.2, 1.5)`` s still polling: the deviation must stay below
   ``tol`` (no drift; judged on the drags that pulled while held: a drag a
   starved server applies only after its hold is counted as ``late``).

Also sampled: the server's RSS (MiB) every ``--sample`` s and its frame rate
(``/api/health``). The JSON report has every drag (particle, pull, release
kind, deviations, settle times), RSS over time and its growth after warm-up,
the frame rate, errors (client, REST, non-finite values, problems in the
server's log) and ``passed``: every release settled within ``--settle`` s, no
drift, no errors, at most 5 % of the drags without effect (a starved server
may apply a short drag's start and end in one frame), RSS growth after warm-up
below ``--max-growth-mb`` (the frame rate is reported, ``frame_rate_held``, but
judged by ``tissue load``). Exit
status 0 when passed, 1 when not, 2 for bad options.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import random
import sys
import time

import numpy as np

from tissue.errors import ParameterError
from tissue_tools.load import (
    FPS_HELD_FRACTION,
    RestPoller,
    ServerProcess,
    _check_json_path,
    percentiles,
    run_with_server,
    sample_rss,
    write_report,
)
from tissue_tools.viser_client import ViewerClient

ABRUPT_FRACTION = 0.2
PULL_MISS_FRACTION = 0.05
POLL_S = 0.05


def deviation(state: dict) -> float:
    """max over particles of |x - x_rest| (data units) in one ``/api/state`` answer."""
    x = np.asarray(state["positions"], dtype=float)
    r = np.asarray(state["rest_positions"], dtype=float)
    return float(np.abs(x - r).max(initial=0.0))


def interior_particles(n: int, params: dict) -> list[int]:
    """Row-major indices of free particles off the border of the physics lattice."""
    lat = params["physics"]["lattice"]
    if isinstance(lat, list | tuple) and len(lat) == 2 and lat[0] * lat[1] == n:
        p, q = int(lat[0]), int(lat[1])
    else:
        p = q = int(round(math.sqrt(n)))
    fixed = params["physics"].get("fixed")
    fixed_set = set(fixed) if isinstance(fixed, list) else set()
    out = [i * q + j for i in range(1, p - 1) for j in range(1, q - 1)
           if i * q + j < n and i * q + j not in fixed_set]
    return out or [i for i in range(n) if i not in fixed_set]


def grab_point(client: ViewerClient, state: dict, i: int) -> np.ndarray:
    """The world point (3,) a browser's pointer gives on particle ``i`` of an
    ``/api/state`` answer: its position in the tissue's coordinates moved by the follow
    frame the client last heard of (the viewer adds the follow shift back to drags)."""
    return client.world(state["positions"][i])


class _Api:
    def __init__(self, client) -> None:
        self.client = client
        self.errors: list[str] = []
        self.nonfinite = 0
        self.retries = 0

    async def state(self) -> dict | None:
        import httpx

        try:
            try:
                r = await self.client.get("/api/state")
            except httpx.RemoteProtocolError:  # an idle keep-alive connection closed: retry once
                self.retries += 1
                r = await self.client.get("/api/state")
        except Exception as exc:  # noqa: BLE001 - counted
            self.errors.append(f"GET /api/state: {type(exc).__name__}: {exc}")
            return None
        if r.status_code != 200:
            self.errors.append(f"GET /api/state -> {r.status_code}")
            return None
        st = r.json()
        pos = np.asarray(st["positions"], dtype=float)
        self.nonfinite += int(pos.size - np.count_nonzero(np.isfinite(pos)))
        return st


async def _soak(server: ServerProcess, seconds: float, seed: int, tol: float, settle_s: float,
                sample_s: float) -> dict:
    import httpx

    rng = random.Random(seed)  # the plan: particles, pulls, holds, releases, idles
    noise = random.Random(seed + 1)  # the pointer's wobble (its count depends on timing)
    t0 = time.perf_counter()
    stop = asyncio.Event()
    rss: list[tuple[float, float]] = []
    health = RestPoller(server.api_url, 0.2, t0)  # only its /api/health sampling is used
    errors: list[str] = []
    drags: list[dict] = []
    nonfinite_ws = 0
    ws_errors: list[str] = []
    async with httpx.AsyncClient(base_url=server.api_url.rstrip("/"), timeout=10.0) as http:
        api = _Api(http)

        async def health_loop() -> None:
            while not stop.is_set():
                await health._health(http)  # retries a dropped keep-alive once, too
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(stop.wait(), 5.0)

        tasks = [asyncio.ensure_future(sample_rss(server, t0, sample_s, rss, stop)),
                 asyncio.ensure_future(health_loop())]
        params = (await http.get("/api/params")).json()
        first = await api.state()
        if first is None:
            raise RuntimeError(f"the server did not answer /api/state: {api.errors}")
        candidates = interior_particles(len(first["positions"]), params)
        rest0 = np.asarray(first["rest_positions"], dtype=float)
        diag = float(np.linalg.norm(np.ptp(rest0, axis=0))) or 1.0
        client = ViewerClient(server.viewer_url, decode=True, name="soak-client")
        await client.connect()
        await asyncio.sleep(1.0)  # replay of the scene, first frames
        end = t0 + seconds
        while time.perf_counter() < end and server.alive():
            st = await api.state()
            if st is None:
                await asyncio.sleep(0.5)
                continue
            i = rng.choice(candidates)
            hit = grab_point(client, st, i)
            d = np.array([rng.gauss(0, 1) for _ in range(3)])
            d /= np.linalg.norm(d) or 1.0
            pull = rng.uniform(0.1, 0.4) * diag
            target = hit + pull * d
            hold = rng.uniform(0.5, 1.5)
            abrupt = rng.random() < ABRUPT_FRACTION
            rec = {"t": round(time.perf_counter() - t0, 2), "particle": i,
                   "pull_mm": round(pull, 4), "hold_s": round(hold, 3),
                   "release": "disconnect" if abrupt else "end"}
            await client.drag("start", hit, target)
            dev_drag = 0.0
            t_hold = time.perf_counter()
            next_poll = t_hold
            while time.perf_counter() - t_hold < hold:
                wobble = np.array([noise.gauss(0, 0.02 * diag) for _ in range(3)])
                await client.drag("update", hit, target + wobble)
                if time.perf_counter() >= next_poll:
                    next_poll += 0.1
                    s2 = await api.state()
                    if s2 is not None:
                        dev_drag = max(dev_drag, deviation(s2))
                await asyncio.sleep(1 / 30)
            if abrupt:
                nonfinite_ws += client.nonfinite
                ws_errors.extend(client.errors)
                await client.close(abrupt=True)
            else:
                await client.drag("end", hit, target)
            t_rel = time.perf_counter()
            dev_release = None
            settle_t = None
            exact_t = None
            while time.perf_counter() - t_rel < settle_s:
                s2 = await api.state()
                if s2 is not None:
                    dv = deviation(s2)
                    if dev_release is None:
                        dev_release = dv
                    if settle_t is None and dv < tol:
                        settle_t = time.perf_counter() - t_rel
                    if dv == 0.0 and not s2["physics_active"]:
                        exact_t = time.perf_counter() - t_rel
                        break
                await asyncio.sleep(POLL_S)
            if abrupt:
                client = ViewerClient(server.viewer_url, decode=True, name="soak-client")
                await client.connect()
            idle = rng.uniform(0.2, 1.5)
            dev_idle = 0.0
            t_idle = time.perf_counter()
            while time.perf_counter() - t_idle < idle:
                s2 = await api.state()
                if s2 is not None:
                    dev_idle = max(dev_idle, deviation(s2))
                await asyncio.sleep(POLL_S)
            rec.update({
                "dev_during_drag_mm": round(dev_drag, 6),
                "dev_at_release_mm": None if dev_release is None else round(dev_release, 6),
                "settle_s": None if settle_t is None else round(settle_t, 3),
                "exact_rest_s": None if exact_t is None else round(exact_t, 3),
                "dev_idle_max_mm": dev_idle,
            })
            drags.append(rec)
        if not server.alive():
            errors.append(f"{time.perf_counter() - t0:.1f}s: the server process exited")
        nonfinite_ws += client.nonfinite
        ws_errors.extend(client.errors)
        if client.closed_by_server:
            ws_errors.append("the server closed the viewer connection")
        await client.close()
        stop.set()
        await asyncio.gather(*tasks, return_exceptions=True)
        errors += api.errors + health.errors + ws_errors
        return {"elapsed_s": time.perf_counter() - t0, "rss": rss, "drags": drags,
                "errors": errors, "nonfinite": nonfinite_ws + api.nonfinite, "fps": health.fps,
                "keepalive_retries": api.retries + health.retries,
                "diag_mm": diag, "candidates": len(candidates)}


def _check(seconds: float, tol: float, settle_s: float, sample_s: float) -> None:
    if not (math.isfinite(seconds) and seconds > 0):
        raise ParameterError(f"duration {seconds!r} s: expected a positive number")
    if not (math.isfinite(tol) and tol > 0):
        raise ParameterError(f"--tol {tol!r}: expected a positive number (data units)")
    if not (math.isfinite(settle_s) and 0 < settle_s <= 600):
        raise ParameterError(f"--settle {settle_s!r}: expected 0 < s <= 600")
    if not (math.isfinite(sample_s) and 0.1 <= sample_s <= 600):
        raise ParameterError(f"--sample {sample_s!r}: expected 0.1..600 s")


def run_soak(seconds: float = 1800.0, seed: int = 0, tol: float = 0.01, settle_s: float = 5.0,
             scene: str = "heart", sample_s: float = 10.0, warmup_s: float | None = None,
             max_growth_mb: float = 30.0) -> dict:
    """Run the soak against a fresh ``tissue serve`` child process; returns the report.

    tol: deviation (data units) that counts as back at rest; settle_s: how long a
    release may take; warmup_s: RSS samples before it are left out of the growth
    figure (default 20 % of the run, at most 120 s)."""
    _check(seconds, tol, settle_s, sample_s)
    warm = min(120.0, 0.2 * seconds) if warmup_s is None else float(warmup_s)
    run = run_with_server(scene, lambda server: _soak(server, seconds, seed, tol, settle_s, sample_s), warm)
    res, problems = run["res"], run["problems"]
    drags = res["drags"]
    unsettled = [d for d in drags if d["settle_s"] is None]
    no_pull = [d for d in drags if d["dev_during_drag_mm"] < tol]
    # A drag the server applied only after its hold (a starved event loop delivers its
    # start late, then its end: in order) pulls during the next idle time: that is a late
    # drag, not drift. Drift is judged on the drags that pulled while held.
    late = [d for d in no_pull if max(d["dev_idle_max_mm"], d["dev_at_release_mm"] or 0) >= tol]
    drifted = [d for d in drags if d["dev_idle_max_mm"] >= tol and d not in no_pull]
    settle = [d["settle_s"] for d in drags if d["settle_s"] is not None]
    exact = [d["exact_rest_s"] for d in drags if d["exact_rest_s"] is not None]
    half = len(settle) // 2
    errors = res["errors"] + [f"server log: {ln}" for ln in problems[:50]]
    if res["nonfinite"]:
        errors.append(f"{res['nonfinite']} non-finite values reached the client / REST")
    fps_vals = [f for _, f in res["fps"][1:]] or [f for _, f in res["fps"]]
    report = {
        "command": "soak",
        "scene": scene,
        "seed": seed,
        "duration_s": round(res["elapsed_s"], 2),
        "tol_mm": tol,
        "settle_limit_s": settle_s,
        "lattice_diagonal_mm": res["diag_mm"],
        "drags": len(drags),
        "releases": {"end": sum(d["release"] == "end" for d in drags),
                     "disconnect": sum(d["release"] == "disconnect" for d in drags)},
        "dev_during_drag_mm": percentiles([d["dev_during_drag_mm"] for d in drags]),
        "dev_at_release_mm": percentiles([d["dev_at_release_mm"] for d in drags
                                          if d["dev_at_release_mm"] is not None]),
        "settle_s": percentiles(settle),
        "exact_rest_s": {**percentiles(exact), "count": len(exact)},
        "settle_s_first_half_median": float(np.median(settle[:half])) if half else None,
        "settle_s_second_half_median": float(np.median(settle[half:])) if half else None,
        "max_dev_after_settle_mm": max((d["dev_idle_max_mm"] for d in drags
                                        if d not in no_pull), default=0.0),
        "unsettled": unsettled[:50],
        "drifted": drifted[:50],
        "no_pull": no_pull[:50],
        "late": late[:50],
        "rss_mb": run["rss_mb"],
        "server_fps": {**percentiles(fps_vals), "min": min(fps_vals, default=0.0),
                       "target": 60.0, "samples": res["fps"]},
        "server_exit_code": run["exit_code"],
        "keepalive_retries": res["keepalive_retries"],
        "machine": run["machine"],
        "errors": errors[:200],
        "error_count": len(errors),
        "per_drag": drags,
    }
    checks = {
        "every_release_settled": not unsettled and bool(drags),
        "no_drift": not drifted,
        # A drag the server could not process within its hold (start and end applied in
        # the same frame on a starved machine) pulls nothing; a broken drag path pulls never.
        "drags_pulled": len(no_pull) <= PULL_MISS_FRACTION * len(drags),
        "no_errors": not errors,
        "memory_bounded": run["rss_mb"]["growth_mb"] < max_growth_mb,
    }
    # Reported, not judged here (the load test judges it): drags make the physics run.
    report["frame_rate_held"] = report["server_fps"]["median"] >= FPS_HELD_FRACTION * 60.0
    report["checks"] = checks
    report["passed"] = all(checks.values())
    return report


def main(minutes: float = 30.0, seed: int = 0, tol: float = 0.01, settle_s: float = 5.0,
         scene: str = "heart", json_path: str | None = None, sample_s: float = 10.0,
         seconds: float | None = None, max_growth_mb: float = 30.0) -> int:
    """``tissue soak``: run, write the JSON, print a summary; 0 when every check passed."""
    duration = float(seconds) if seconds is not None else float(minutes) * 60.0
    _check(duration, tol, settle_s, sample_s)
    _check_json_path(json_path)
    from tissue.scene import resolve_scene

    resolve_scene(scene)  # a bad scene is a user error before anything starts
    report = run_soak(duration, seed, tol, settle_s, scene, sample_s, max_growth_mb=max_growth_mb)
    if json_path:
        write_report(report, json_path)
    out = sys.stderr if not json_path or json_path == "-" else sys.stdout
    r, s = report["rss_mb"], report["settle_s"]
    print(f"soak: {report['drags']} drags ({report['releases']['disconnect']} released by "
          f"disconnecting) in {report['duration_s']:.0f} s ({scene}, seed {seed})", file=out)
    print(f"  pull: deviation during drags median {report['dev_during_drag_mm']['median']:.3f} "
          f"max {report['dev_during_drag_mm']['max']:.3f} mm", file=out)
    print(f"  back within {tol:g} mm after median {s['median']:.2f} s, max {s['max']:.2f} s; "
          f"exactly at rest after median {report['exact_rest_s']['median']:.2f} s; "
          f"max deviation after settling {report['max_dev_after_settle_mm']:.2e} mm", file=out)
    print(f"  RSS MiB start {r['start']:.1f} end {r['end'] or 0:.1f} max {r['max']:.1f} "
          f"growth after warm-up {r['growth_mb']:+.1f} ({r['slope_mb_per_min']:+.2f}/min); "
          f"server fps median {report['server_fps']['median']:.1f}", file=out)
    print(f"  errors {report['error_count']}, checks {report['checks']}, "
          f"{'PASSED' if report['passed'] else 'FAILED'}", file=out)
    return 0 if report["passed"] else 1


__all__ = ["run_soak", "main", "deviation", "interior_particles"]
