"""A real headless Chromium page on a ``tissue serve --mode private --workers 2`` whose tab
lives on worker w1: after ``kill -9`` of w1 the page reconnects by itself (viser's client
retries every second) and shows its own tissue again, same session id, with the structural k
set before the kill, and no second tissue was made for it."""

from __future__ import annotations

import os
import re
import signal
import time

import httpx
import psutil
import pytest
from servers import still_heart
from timing import limit, poll

from tissue_app.rendering.chromium import launch_context
from tissue_tools.load import ServerProcess

from .conftest import SMALL_H, SMALL_W, open_page

pytestmark = pytest.mark.browser

#: structural k no scene starts with (force/mm; the slider's step is 0.5)
K_TAB = 151.5
#: a killed worker's tab shows its tissue again within this (s, quiet machine): the restore's
#: 10 s plus a page's GUI rebuild in software WebGL
BACK_S = 20.0
PAGE_TIMEOUT_S = 90.0
_INPUTS_JS = "() => Array.from(document.querySelectorAll('input')).map(i => i.value)"


def _shown_session(page) -> str | None:
    m = re.search(r"session\s+((?:w\d-)?[0-9a-f]{8})\s+\(private\)",
                  page.evaluate("() => document.body.innerText"))
    return m.group(1) if m else None


def _shows_k(page) -> bool:
    return any(v in ("151.5", "151.50") for v in page.evaluate(_INPUTS_JS))


def test_a_page_whose_worker_is_killed_comes_back_to_its_tissue(tmp_path):
    scene = still_heart(tmp_path)  # still: cheap sessions
    srv = ServerProcess(str(scene), extra_args=["--mode", "private", "--workers", "2",
                                                "--max-sessions", "3"]).start()
    try:
        http = httpx.Client(base_url=srv.viewer_url, timeout=limit(30))  # loopback: lecturer
        assert poll(lambda: http.get("/api/ready").json()["max_sessions"] == 6, 60, 0.2)
        filler = http.post("/api/sessions").json()["id"]  # the main process: w1 has more room
        assert "-" not in filler, filler
        time.sleep(0.6)  # the pool's counts follow its next status read
        with launch_context(SMALL_W, SMALL_H) as ctx:
            page = open_page(ctx, srv.viewer_url, size=(SMALL_W, SMALL_H),
                             timeout=PAGE_TIMEOUT_S).page
            assert poll(lambda: _shown_session(page) is not None, 20, 0.25)
            sid = _shown_session(page)
            assert sid.startswith("w1-"), sid
            r = http.patch(f"/api/sessions/{sid}/params",
                           json={"physics": {"structural": {"k": K_TAB}}})
            assert r.status_code == 200, r.text
            assert poll(lambda: _shows_k(page), 20, 0.2), "the panel follows the PATCH"
            (old,) = [p for p in psutil.Process(srv.pid).children() if "w1-" in p.cmdline()]
            t0 = time.monotonic()
            os.kill(old.pid, signal.SIGKILL)
            assert poll(lambda: _shown_session(page) is None, 10, 0.1), \
                "the page never lost its worker's connection"

            def back() -> bool:
                listed = {e["id"]: e for e in http.get("/api/sessions").json()}
                return listed.get(sid, {}).get("clients") == 1 and \
                    _shown_session(page) == sid and _shows_k(page)

            assert poll(back, BACK_S, 0.2), (_shown_session(page), srv.log()[-3000:])
            print(f"the page showed its tissue again {time.monotonic() - t0:.2f} s after the "
                  "kill")
            ids = sorted(e["id"] for e in http.get("/api/sessions").json())
            assert ids == sorted(["default", filler, sid]), ids  # no new tissue for the tab
            assert http.get(f"/api/sessions/{sid}/params").json()["physics"]["structural"][
                "k"] == K_TAB
    finally:
        assert srv.stop() == 0
