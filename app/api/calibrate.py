"""``POST /api/calibrate``: calibration as a background job (issue 14).

``POST /api/calibrate {"measurement", "fit", "starts", "seed"}`` validates the
request (bad measurement or parameter names: 422 naming the field), snapshots
the running scene and queues a job: 202 with its id. ``GET
/api/calibrate/{id}`` reports ``status`` (queued / running / done / failed),
``progress`` (0..1, starts finished) and, when done, the calibration report.
One job runs at a time on its own thread (numpy / scipy work, never on the
simulation thread or the event loop); ``MAX_PENDING`` jobs may wait or run,
more are refused with 429. ``DELETE /api/calibrate/{id}`` cancels a job (a
queued one never starts, a running one stops after its current start). The
last ``KEEP_JOBS`` jobs are kept. Starting and cancelling need the token when
the server has one.
"""

from __future__ import annotations

import queue
import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from tissue.calibration.calibrate import calibrate
from tissue.calibration.measurement import (
    Measurement,
    check_measurement,
    load_measurement,
    measurement_from_dict,
)
from tissue.calibration.parameters import parse_fit
from tissue.errors import TissueError

MAX_PENDING = 2
KEEP_JOBS = 8


class CalibrateRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    measurement: dict[str, Any] | str = Field(
        description="a measurement object (docs/measurement.schema.json), or the name of a "
        "measurement file in the server's data directory")
    fit: Annotated[list[Annotated[str, Field(max_length=64)]], Field(min_length=1,
                                                                      max_length=32)]
    starts: Annotated[int, Field(ge=1, le=16)] = 1
    seed: Annotated[int, Field(ge=0, le=2**31)] = 0


class JobCreated(BaseModel):
    id: str
    status: str


class JobState(BaseModel):
    id: str
    status: str = Field(description="queued | running | done | failed | cancelled")
    progress: float
    created: float
    error: str | None = None
    result: dict[str, Any] | None = None


class _Cancelled(Exception):
    pass


class CalibrationJobs:
    """Queued calibration jobs and their one worker thread (started on first use)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._jobs: OrderedDict[str, dict] = OrderedDict()
        self._queue: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None

    def submit(self, scene, measurement: Measurement, fit: list[str], starts: int,
               seed: int) -> dict:
        with self._lock:
            pending = sum(j["status"] in ("queued", "running") for j in self._jobs.values())
            if pending >= MAX_PENDING:
                raise HTTPException(status_code=429, detail=f"{pending} calibration jobs are "
                                    "queued or running; try again when one has finished")
            job = {"id": uuid.uuid4().hex[:12], "status": "queued", "progress": 0.0,
                   "created": time.time(), "error": None, "result": None}
            self._jobs[job["id"]] = job
            while len(self._jobs) > KEEP_JOBS:
                old = next(iter(self._jobs))
                if self._jobs[old]["status"] in ("queued", "running"):
                    break
                self._jobs.pop(old)
            if self._thread is None:
                self._thread = threading.Thread(target=self._work, name="calibration-jobs",
                                                daemon=True)
                self._thread.start()
        self._queue.put((job, scene, measurement, fit, starts, seed))
        return job

    def get(self, job_id: str) -> dict | None:
        with self._lock:
            job = self._jobs.get(job_id)
            return dict(job) if job is not None else None

    def cancel(self, job_id: str) -> dict | None:
        with self._lock:
            job = self._jobs.get(job_id)
            if job is not None and job["status"] in ("queued", "running"):
                job["status"] = "cancelled"
            return dict(job) if job is not None else None

    def _set(self, job: dict, **values) -> None:
        with self._lock:
            job.update(values)

    def _work(self) -> None:
        while True:
            job, scene, measurement, fit, starts, seed = self._queue.get()
            with self._lock:
                if job["status"] == "cancelled":
                    continue
                job["status"] = "running"

            def progress(done: int, total: int, job=job) -> None:
                with self._lock:
                    if job["status"] == "cancelled":
                        raise _Cancelled
                    job["progress"] = done / max(total, 1)

            try:
                result = calibrate(scene, measurement, fit, starts=starts, seed=seed,
                                   scheduler="serial", progress=progress)
                self._set(job, status="done", progress=1.0, result=result)
            except _Cancelled:
                pass
            except TissueError as exc:
                self._set(job, status="failed", error=str(exc))
            except Exception as exc:  # noqa: BLE001 - a bug must not kill the worker thread
                self._set(job, status="failed", error=f"internal error: {type(exc).__name__}")


def build_calibrate_router(get_ctx: Callable, resolve_file: Callable) -> APIRouter:
    """The routes; ``get_ctx`` is the app's context dependency and ``resolve_file(ctx, name)``
    its data-directory file resolution (:mod:`tissue_app.api.app` passes them: this module
    does not import it). The token, Host and Origin are checked for every route by the app's
    front (:class:`tissue_app.front.Guard`)."""
    # like every route: 400 (a body that is not JSON) and 413 (a body over the size limit)
    r = APIRouter(prefix="/api", responses={400: {"description": "a body that is not JSON"},
                                            413: {"description": "a body over the size limit"}})
    jobs = CalibrationJobs()

    @r.post("/calibrate", status_code=202, response_model=JobCreated,
            responses={403: {"description": "a measurement file outside --data-dir"},
                       422: {"description": "bad measurement or fit"},
                       429: {"description": "too many jobs"}})
    def start(body: CalibrateRequest, ctx=Depends(get_ctx)):
        if isinstance(body.measurement, str):
            meas = load_measurement(resolve_file(ctx, body.measurement))
        else:
            meas = measurement_from_dict(body.measurement, "measurement")
        parse_fit(body.fit)  # a bad name is a 422 now, not a failed job
        scene = ctx.session.call(lambda sim: sim.scene.model_copy(deep=True))
        # values beyond the scene's bounds are a 422 now, not a job "done" with null results
        check_measurement(meas, scene, source=body.measurement if isinstance(
            body.measurement, str) else "measurement")
        job = jobs.submit(scene, meas, body.fit, body.starts, body.seed)
        return JSONResponse(status_code=202, content={"id": job["id"], "status": job["status"]})

    def found(job: dict | None, job_id: str) -> dict:
        if job is None:
            raise HTTPException(status_code=404, detail=f"no calibration job {job_id!r}")
        return job

    missing = {404: {"description": "no such job"}}

    @r.get("/calibrate/{job_id}", response_model=JobState, responses=missing)
    def status(job_id: str):
        return found(jobs.get(job_id), job_id)

    @r.delete("/calibrate/{job_id}", response_model=JobState, responses=missing)
    def cancel(job_id: str):
        return found(jobs.cancel(job_id), job_id)

    return r
