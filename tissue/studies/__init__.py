"""Parameter studies on Dask.

    runner   run_tasks(fn, tasks, scheduler): serial, an embedded LocalCluster or a cluster
    scenes   scenes as task payloads (TOML text, dotted values) and THE scene -> model call
    sweep    ``tissue sweep``: the cartesian product of varied scene fields, metrics, CSV, plot

Importing this package never imports dask (the runner imports it when it is used).
"""

from tissue.studies.runner import StudiesUnavailable, run_tasks

__all__ = ["StudiesUnavailable", "run_tasks"]
