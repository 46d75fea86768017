"""``POST /api/calibrate``: calibration as a background job.

``POST /api/calibrate {"measurement", "fit", "starts", "seed"}`` validates the
request (bad measurement or parameter names, a model over ``MAX_JOB_PARTICLES``
particles: 422 naming the field), snapshots the running scene and queues a job: 202
with its id. ``GET /api/calibrate/{id}`` reports ``status`` (queued / running /
cancelling / done / failed / cancelled), ``progress`` (0..1, starts finished) and, when
done, the calibration report.

One job runs at a time on its own thread (numpy / scipy work, never on the simulation
thread or the event loop). ``MAX_PENDING`` jobs may wait, run or be cancelling; more are
refused with 429. ``DELETE /api/calibrate/{id}`` cancels a job: a queued one never
starts; a running one is told to stop and stops inside its current start (the solver
asks before every linear solve, :class:`tissue.calibration.problem.Cancelled`), showing
"cancelling" (and counting against ``MAX_PENDING``) until its work has really ended. A
job's inputs (the measurement, the scene copy) are dropped the moment it ends, whatever
the outcome; only the last ``KEEP_JOBS`` jobs' states are kept. The server's stop cancels
every job (:meth:`CalibrationJobs.stop`). Starting and cancelling need the token when the
server has one.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from tissue.calibration.calibrate import Cancelled, calibrate
from tissue.calibration.measurement import (
    Measurement,
    check_measurement,
    load_measurement,
    measurement_from_dict,
)
from tissue.calibration.parameters import parse_fit
from tissue.errors import TissueError

log = logging.getLogger("tissue.calibrate")

#: jobs queued, running or cancelling at once; one more gets 429
MAX_PENDING = 2
#: finished jobs whose state (and report) GET still shows
KEEP_JOBS = 8
#: most particles of a model a job fits (the measurement's rest lattice, else the scene's
#: physics lattice): one linear solve of a 64 x 64 static solve takes ~2.4 s here (the
#: unit of work a cancel waits for)
MAX_JOB_PARTICLES = 64 * 64
#: how long :meth:`CalibrationJobs.stop` waits for a running job's thread (s)
STOP_JOIN_S = 1.0

ACTIVE = ("queued", "running", "cancelling")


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
    status: str = Field(description="queued | running | cancelling | done | failed | "
                        "cancelled")
    progress: float
    created: float
    error: str | None = None
    result: dict[str, Any] | None = None


@dataclass(eq=False)
class Job:
    """One calibration job. ``payload`` (scene copy, measurement, fit, starts, seed) is
    held only while the job is queued or running; ``cancel`` tells a running job to stop."""

    id: str
    payload: tuple | None
    created: float = field(default_factory=time.time)
    status: str = "queued"
    progress: float = 0.0
    error: str | None = None
    result: dict | None = None
    cancel: threading.Event = field(default_factory=threading.Event)

    def state(self) -> dict:
        return {"id": self.id, "status": self.status, "progress": self.progress,
                "created": self.created, "error": self.error, "result": self.result}


class CalibrationJobs:
    """Calibration jobs and the one thread that runs them in turn (started when a job is
    queued, ended when none waits). The queue holds job ids (at most ``MAX_PENDING``)."""

    def __init__(self, max_pending: int = MAX_PENDING, keep: int = KEEP_JOBS) -> None:
        self.max_pending, self.keep = max_pending, keep
        self._lock = threading.Lock()
        self._jobs: OrderedDict[str, Job] = OrderedDict()
        self._waiting: deque[str] = deque()
        self._thread: threading.Thread | None = None
        self._closed = False

    def submit(self, scene, measurement: Measurement, fit: list[str], starts: int,
               seed: int) -> dict:
        with self._lock:
            if self._closed:
                raise HTTPException(status_code=503, detail="the server is stopping")
            pending = [j.status for j in self._jobs.values() if j.status in ACTIVE]
            if len(pending) >= self.max_pending:
                raise HTTPException(status_code=429, headers={"Retry-After": "5"}, detail=(
                    f"{len(pending)} calibration jobs are {' / '.join(sorted(set(pending)))} "
                    f"(at most {self.max_pending}); try again when one has ended"))
            job = Job(uuid.uuid4().hex[:12], (scene, measurement, list(fit), starts, seed))
            self._jobs[job.id] = job
            self._waiting.append(job.id)
            ended = [i for i, j in self._jobs.items() if j.status not in ACTIVE]
            for old in ended[:max(0, len(self._jobs) - self.keep)]:
                del self._jobs[old]
            if self._thread is None:
                self._thread = threading.Thread(target=self._work, name="calibration-jobs",
                                                daemon=True)
                self._thread.start()
            return job.state()

    def get(self, job_id: str) -> dict | None:
        with self._lock:
            job = self._jobs.get(job_id)
            return job.state() if job is not None else None

    def cancel(self, job_id: str) -> dict | None:
        with self._lock:
            job = self._jobs.get(job_id)
            if job is not None:
                self._cancel(job)
            return job.state() if job is not None else None

    def _cancel(self, job: Job) -> None:
        """Under the lock: a queued job ends now, a running one is told to stop."""
        if job.status == "queued":
            self._waiting.remove(job.id)
            job.status, job.payload = "cancelled", None
        elif job.status == "running":
            job.status = "cancelling"
            job.cancel.set()

    def stop(self, timeout: float = STOP_JOIN_S) -> bool:
        """:meth:`close`, then :meth:`join`."""
        self.close()
        return self.join(timeout)

    def close(self) -> None:
        """Cancel every job and refuse new ones (503); returns at once."""
        with self._lock:
            self._closed = True
            for job in list(self._jobs.values()):
                self._cancel(job)

    def join(self, timeout: float = STOP_JOIN_S) -> bool:
        """Wait up to ``timeout`` s for the job thread to end; whether it has."""
        thread = self._thread
        if thread is not None:
            thread.join(timeout)
            if thread.is_alive():
                log.warning("a calibration job did not stop within %.1f s", timeout)
                return False
        return True

    @property
    def thread(self) -> threading.Thread | None:
        """The thread running jobs now (None when none waits or runs)."""
        return self._thread

    def _work(self) -> None:
        while True:
            with self._lock:
                if not self._waiting:
                    self._thread = None  # a later submit starts a new thread
                    return
                job = self._jobs[self._waiting.popleft()]
                job.status = "running"
            self._run(job)

    def _run(self, job: Job) -> None:
        """Run one job; its payload is dropped when it ends, whatever the outcome."""
        def progress(done: int, total: int) -> None:
            with self._lock:
                job.progress = done / max(total, 1)

        end: dict = {"status": "failed"}
        try:
            scene, measurement, fit, starts, seed = job.payload
            result = calibrate(scene, measurement, fit, starts=starts, seed=seed,
                               scheduler="serial", progress=progress,
                               should_stop=job.cancel.is_set)
            end = {"status": "done", "progress": 1.0, "result": result}
        except Cancelled:
            end = {"status": "cancelled"}
        except TissueError as exc:
            end["error"] = str(exc)
        except Exception as exc:  # noqa: BLE001 - a bug must not kill the worker thread
            log.exception("calibration job %s failed", job.id)
            end["error"] = f"internal error: {type(exc).__name__}"
        finally:
            with self._lock:
                if job.cancel.is_set():  # cancelled meanwhile: its result is not wanted
                    end = {"status": "cancelled"}
                job.payload = None
                for k, v in end.items():
                    setattr(job, k, v)


def job_particles(scene, measurement: Measurement) -> int:
    """Particles of the model a job fits: the measurement's rest lattice, else the scene's
    physics lattice."""
    if measurement.rest is not None:
        return len(measurement.rest) * len(measurement.rest[0])
    p, q = scene.physics_lattice()
    return int(p) * int(q)


def build_calibrate_router(get_ctx: Callable, resolve_file: Callable,
                           jobs: CalibrationJobs | None = None) -> APIRouter:
    """The routes; ``get_ctx`` is the app's context dependency and ``resolve_file(ctx, name)``
    its data-directory file resolution (:mod:`tissue_app.web.api.app` passes them: this module
    does not import it); ``jobs``: the job table (the app keeps it to stop it with the
    server). The token, Host and Origin are checked for every route by the app's front
    (:class:`tissue_app.web.gateway.Guard`)."""
    # like every route: 400 (a body that is not JSON) and 413 (a body over the size limit)
    r = APIRouter(prefix="/api", responses={400: {"description": "a body that is not JSON"},
                                            413: {"description": "a body over the size limit"}})
    jobs = jobs if jobs is not None else CalibrationJobs()

    @r.post("/calibrate", status_code=202, response_model=JobCreated,
            responses={403: {"description": "a measurement file outside --data-dir"},
                       422: {"description": "bad measurement or fit, or a model too large"},
                       429: {"description": "too many jobs"}})
    def start(body: CalibrateRequest, ctx=Depends(get_ctx)):
        if isinstance(body.measurement, str):
            meas = load_measurement(resolve_file(ctx, body.measurement))
        else:
            meas = measurement_from_dict(body.measurement, "measurement")
        parse_fit(body.fit)  # a bad name is a 422 now, not a failed job
        scene = ctx.loop.call(lambda sim: sim.scene.model_copy(deep=True), reads=True)
        # values beyond the scene's bounds are a 422 now, not a job "done" with null results
        check_measurement(meas, scene, source=body.measurement if isinstance(
            body.measurement, str) else "measurement")
        n = job_particles(scene, meas)
        if n > MAX_JOB_PARTICLES:
            where = "measurement.rest" if meas.rest is not None else "the scene's physics.lattice"
            raise HTTPException(status_code=422, detail=f"{where}: a model of {n} particles; "
                                f"a calibration job fits at most {MAX_JOB_PARTICLES}")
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
