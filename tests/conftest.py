"""Session-wide: the machine's timing baseline (tests/timing.py), measured at the start and
shown in pytest's header, so a slow pass says why it was slow."""

from __future__ import annotations

import timing


def pytest_report_header(config) -> str:
    m = timing.measure()
    return (f"timing baseline: slowness {m['slowness']:.2f} (contention {m['contention']:.2f}, "
            f"cpu factor {m['cpu_factor']:.2f}; workload {m['cpu_s'] * 1e3:.0f} ms CPU in "
            f"{m['wall_s'] * 1e3:.0f} ms wall); time limits scale by it")
