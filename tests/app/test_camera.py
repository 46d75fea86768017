"""The camera framed on a scene's whole playback cycle (app/viewer/camera.py ``fit_points``):
its closed-form distance against a bisection on the projection itself, and tight."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tissue.scene import resolve_scene
from tissue.simulation import Simulation
from tissue_app.viewer.camera import CameraPose, camera_for_surface, project_ndc


@pytest.fixture(scope="module")
def heart():
    sim = Simulation(resolve_scene("heart"))
    return sim.vertices(), sim.display.faces, sim.display.uv, sim.cycle_points()


def _fits(pose: CameraPose, points, fov_deg, page, panel_px, margin=0.8) -> bool:
    """Every point inside ``margin`` of the free part of the canvas (left of the panel)."""
    phi = min(max(panel_px / page[0], 0.0), 0.45)
    ndc = project_ndc(pose, points, fov_deg, page[0] / page[1])
    return bool(np.all(np.abs(ndc[:, 0] + phi) <= margin * (1 - phi))
                and np.all(np.abs(ndc[:, 1]) <= margin))


def _bisected(points, pose: CameraPose, fov_deg, page, panel_px) -> float:
    """The smallest fitting distance along the pose's axis, by bisection on the projection
    (the look-at moved with the distance exactly as fit_points moves it)."""
    axis = (pose.position - pose.look_at) / np.linalg.norm(pose.position - pose.look_at)
    right = np.cross(-axis, pose.up)
    right /= np.linalg.norm(right)
    d0 = float(np.linalg.norm(pose.position - pose.look_at))
    phi = min(max(panel_px / page[0], 0.0), 0.45)
    tx = math.tan(math.radians(fov_deg) / 2) * page[0] / page[1]
    centre = pose.look_at - phi * d0 * tx * right

    def at(d):
        look = centre + phi * d * tx * right
        return CameraPose(look + d * axis, look, pose.up)

    lo, hi = 1e-6 * d0, 4.0 * d0
    assert _fits(at(hi), points, fov_deg, page, panel_px)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if _fits(at(mid), points, fov_deg, page, panel_px) else (mid, hi)
    return hi


@pytest.mark.parametrize("view", ["front", "top", "side"])
@pytest.mark.parametrize("page,panel_px", [((1280, 720), 320), ((800, 600), 0), ((390, 844), 300)])
def test_the_cycle_is_framed_at_the_smallest_distance_that_fits(heart, view, page, panel_px):
    verts, faces, uv, extent = heart
    fov = 50.0
    pose = camera_for_surface(verts, faces, view, uv=uv, fov_deg=fov, extent=extent,
                              page=page, panel_px=panel_px)
    d = float(np.linalg.norm(pose.position - pose.look_at))
    assert _fits(pose, extent, fov, page, panel_px), "a point of the cycle is out of view"
    assert d == pytest.approx(_bisected(extent, pose, fov, page, panel_px), rel=1e-9)
    # centred in the free part: the projected box's middle within the centring tolerance
    phi = min(panel_px / page[0], 0.45)
    ndc = project_ndc(pose, extent, fov, page[0] / page[1])
    assert abs(0.5 * (ndc[:, 0].min() + ndc[:, 0].max()) + phi) < 2e-3
    assert abs(0.5 * (ndc[:, 1].min() + ndc[:, 1].max())) < 2e-3


def test_a_flat_patch_on_the_camera_axis_still_projects():
    # every point on the axis through the centre: the distance must keep them in front
    pts = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    from tissue_app.viewer.camera import fit_points

    pose = fit_points(pts, np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]),
                      fov_deg=50.0, page=(800, 600), panel_px=200)
    z = (pts - pose.position) @ ((pose.look_at - pose.position)
                                 / np.linalg.norm(pose.look_at - pose.position))
    assert (z > 0).all()
    assert np.isfinite(project_ndc(pose, pts, 50.0, 800 / 600)).all()
