"""Wire-level drags land where a browser's would (issue 12): ``tissue soak`` and the load
tools send viser drag messages, whose points are WORLD points; the viewer draws the tissue
under the ``/tissue`` frame that "follow the tissue" moves by ``-shift`` and adds the shift
back to every drag. On the branch start the soak sent ``/api/state`` positions (the
tissue's own coordinates) as they were, so every grab missed its particle by the follow
shift (about 1-3 mm once the patch has slid).
"""

from __future__ import annotations

import asyncio
import time

import numpy as np
import timing

from tissue_tools.soak import grab_point
from tissue_tools.viser_client import ViewerClient

from .conftest import wait_for

PARTICLE = 120


def test_a_client_drag_grabs_the_particle_it_aimed_at_while_the_view_follows(live_server):
    srv = live_server
    srv.loop.call(lambda sim: (sim.end_all_drags(), sim.reset(),
                                  sim.set_playback(playing=True)))
    srv.viewer.set_follow(True)
    # the patch slides with breathing: wait until the follow frame has moved it noticeably
    assert wait_for(lambda: np.linalg.norm(srv.viewer.follower.shift) > 0.3,
                    timing.limit(20.0)), srv.viewer.follower.shift
    srv.loop.call(lambda sim: sim.set_playback(playing=False))  # hold it there

    async def run():
        c = ViewerClient(srv.viewer_url, decode=True, name="wire-drag")
        await c.connect()
        try:
            t0 = time.perf_counter()  # the low-pass settles; the client hears where it is
            while np.abs(c.root_position + srv.viewer.follower.shift).max() > 1e-3:
                assert time.perf_counter() - t0 < timing.limit(10.0), (
                    c.root_position, srv.viewer.follower.shift)
                await asyncio.sleep(0.05)
            shift = srv.viewer.follower.shift.copy()
            info = srv.loop.latest()
            p = info.positions[PARTICLE].astype(float)
            hit = grab_point(c, {"positions": info.positions.tolist()}, PARTICLE)  # the soak's aim
            await c.drag("start", hit, hit)
            t0 = time.perf_counter()
            while not srv.loop.latest().drags:
                assert time.perf_counter() - t0 < timing.limit(10.0), "the drag never arrived"
                await asyncio.sleep(0.05)
            drag = next(iter(srv.loop.latest().drags.values()))
            await c.drag("end", hit, hit)
            return p, drag, shift
        finally:
            await c.close()

    p, drag, shift = asyncio.run(run())
    srv.loop.call(lambda sim: (sim.end_all_drags(), sim.reset()))
    # the grabbed material point is the aimed particle (its position when grabbed)
    miss = float(np.linalg.norm(drag.rest - p))
    assert miss < 0.1 * float(np.linalg.norm(shift)), (miss, shift)
