"""THE task runner of studies: independent tasks, serially or on Dask.

``run_tasks(fn, tasks, scheduler)`` applies ``fn`` to every task and returns
the results in task order:

    scheduler = "serial"            in this process, one after the other
    scheduler = None / "local"      an embedded ``dask.distributed.LocalCluster``
                                    (processes, one single-threaded worker per core,
                                    no dashboard, loopback only), started and stopped here
    scheduler = "tcp://host:8786"   an existing Dask cluster, the same tasks unchanged

``fn`` must be a module-level function of the installed package and each task
plain picklable data (e.g. a scene's TOML text and the values to set): workers
need nothing but the installed package, no shared files. Dask is optional
(extra ``studies``); without it the distributed paths raise
:class:`StudiesUnavailable` (a user error: the CLI prints one line, exit 2).
A LocalCluster costs a few seconds to start (``info["start_s"]``).
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Callable, Iterable
from typing import Any

from tissue.errors import TissueError

__all__ = ["StudiesUnavailable", "run_tasks", "terminal_progress"]

INSTALL_HINT = "pip install 'tissue-sim[studies]'"


class StudiesUnavailable(TissueError):
    """dask.distributed is not installed."""


def _distributed():
    try:
        import distributed
    except ImportError:
        raise StudiesUnavailable(f"parallel studies need Dask: {INSTALL_HINT} "
                                 "(or run with --scheduler serial)") from None
    return distributed


def run_tasks(fn: Callable[[Any], Any], tasks: Iterable[Any], scheduler: str | None = None,
              workers: int | None = None,
              progress: Callable[[int, int], None] | None = None,
              info: dict | None = None) -> list:
    """``[fn(t) for t in tasks]``, serially or as Dask tasks; results in task order.

    workers: LocalCluster size (default: one per core). progress(done, total) is
    called as tasks finish. info: optional dict filled with ``scheduler``,
    ``workers``, ``start_s`` (cluster start / connect, s) and ``run_s`` (s).
    A task's exception is raised here.
    """
    tasks = list(tasks)
    total = len(tasks)
    info = {} if info is None else info
    t0 = time.perf_counter()
    if scheduler == "serial" or total == 0:
        info.update(scheduler="serial", workers=1, start_s=0.0)
        out = []
        for i, task in enumerate(tasks):
            out.append(fn(task))
            if progress:
                progress(i + 1, total)
        info["run_s"] = time.perf_counter() - t0
        return out
    dist = _distributed()
    cluster = None
    if scheduler in (None, "local"):
        n = int(workers or os.cpu_count() or 1)
        cluster = dist.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                    dashboard_address=None, host="127.0.0.1",
                                    silence_logs=logging.ERROR)
        client = dist.Client(cluster)
        info.update(scheduler="local", workers=n)
    else:
        try:
            client = dist.Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise StudiesUnavailable(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        info.update(scheduler=scheduler,
                    workers=len(client.scheduler_info().get("workers", {})))
    t1 = time.perf_counter()
    info["start_s"] = t1 - t0
    try:
        futures = client.map(fn, tasks, pure=False)
        done = 0
        for _ in dist.as_completed(futures):
            done += 1
            if progress:
                progress(done, total)
        out = client.gather(futures)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    info["run_s"] = time.perf_counter() - t1
    return out


def terminal_progress(label: str, stream=None) -> Callable[[int, int], None] | None:
    """A ``progress(done, total)`` bar on stderr when it is a terminal, else None."""
    stream = stream or sys.stderr
    if not stream.isatty():
        return None

    def show(done: int, total: int) -> None:
        width = 30
        bar = "#" * int(width * done / max(total, 1))
        stream.write(f"\r{label} [{bar:<{width}}] {done}/{total}")
        if done >= total:
            stream.write("\n")
        stream.flush()

    return show
