"""Camera checks: calibration projection vs label masks, camera model, frame occlusion."""

from __future__ import annotations

import numpy as np
import pytest

from c3jepa_ros.sim.calibration import project
from c3jepa_ros.sim.camera_model import CameraModel
from c3jepa_ros.sim.control import rotation, yaw_of
from c3jepa_ros.sim.render import LABEL_FRAME, LABEL_TARGET
from c3jepa_ros.sim.world import SimWorld

CENTROID_TOL_PX = 2.5


@pytest.fixture(scope="module")
def world():
    w = SimWorld(seed=21, image_size=96)
    yield w
    w.close()


def _look_at_target(world: SimWorld, cam: str, dist: float, offset=(0.0, 0.0)) -> None:
    """Put the vehicle so that the target lies ``dist`` m along ``cam``'s optical axis (shifted in pixels' plane)."""
    world.reset()
    T = np.asarray(world.calibration()[cam]["T_body_cam"])
    tgt = world.poses()["target"][:3]
    yaw = yaw_of(world.poses()["target"][3:]) + 0.9  # target seen obliquely
    Rz = rotation(np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]))
    p_cam_body = T[:3, 3] + dist * T[:3, 2] + offset[0] * T[:3, 0] + offset[1] * T[:3, 1]
    world.set_vehicle_pose(tgt - Rz @ p_cam_body, yaw)


# the rear (reference) view looks at the gripper in its centre, so its target is placed lower
CASES = [(cam, off) for cam in ("front", "right", "bottom") for off in ((0.0, 0.0), (0.5, -0.3))] + [
    ("rear", (0.0, 0.9)), ("rear", (-0.6, 1.1))]


@pytest.mark.parametrize("cam,offset", CASES)
def test_projected_target_centroid_matches_mask(world, cam, offset):
    _look_at_target(world, cam, 3.5, offset)
    frames = world.render(clean=True)
    v = world.cameras.index(cam)
    mask = frames.masks[v]
    ys, xs = np.nonzero(mask == LABEL_TARGET)
    assert len(xs) > 40, f"{cam}: target hardly visible ({len(xs)} px)"
    uv = project(world.poses()["target"][None, :3], world.poses()["vehicle"], world.calibration()[cam])[0]
    err = np.hypot(xs.mean() - uv[0], ys.mean() - uv[1])
    assert err < CENTROID_TOL_PX, f"{cam}: mask centroid ({xs.mean():.1f}, {ys.mean():.1f}) vs projection {uv}"
    assert frames.visibility[v, 0] == pytest.approx(len(xs) / mask.size)


def test_every_view_is_partly_occluded_by_the_frame(world):
    world.reset()
    frames = world.render(clean=True)
    frac = (frames.masks == LABEL_FRAME).mean(axis=(1, 2))  # [V]
    assert np.all(frac > 0.02) and np.all(frac < 0.6), dict(zip(world.cameras, frac.round(3)))


def test_camera_model_attenuates_red_more_than_blue_with_range():
    model = CameraModel(noise_std=0.0)
    rgb = np.full((4, 4, 3), 200, np.uint8)
    near = model.apply(rgb, np.full((4, 4), 1.0, np.float32), None).astype(float)
    far = model.apply(rgb, np.full((4, 4), 5.0, np.float32), None).astype(float)
    np.testing.assert_allclose(near[0, 0], 200 * np.exp(-np.array([0.3, 0.3, 0.09]) * 1.0), atol=0.6)
    np.testing.assert_allclose(far[0, 0], 200 * np.exp(-np.array([0.3, 0.3, 0.09]) * 5.0), atol=0.6)
    assert far[0, 0, 0] / near[0, 0, 0] < far[0, 0, 2] / near[0, 0, 2]


def test_camera_model_noise_std():
    model = CameraModel()
    rgb = np.full((128, 128, 3), 128, np.uint8)
    out = model.apply(rgb, np.zeros((128, 128), np.float32), np.random.default_rng(0)).astype(float) / 255.0
    assert np.std(out - 128 / 255.0) == pytest.approx(0.02, rel=0.1)


def test_backscatter_veils_distant_pixels():
    model = CameraModel(noise_std=0.0, backscatter=True)
    far = model.apply(np.zeros((2, 2, 3), np.uint8), np.full((2, 2), 50.0, np.float32), None)
    assert far[0, 0, 2] > 40 and far[0, 0, 2] > far[0, 0, 0]


def test_render_shapes_and_rng_determinism():
    a, b = SimWorld(seed=5, image_size=64), SimWorld(seed=5, image_size=64)
    fa, fb = a.render(), b.render()
    assert fa.rgb.shape == (4, 64, 64, 3) and fa.masks.shape == (4, 64, 64)
    np.testing.assert_array_equal(fa.rgb, fb.rgb)
    np.testing.assert_array_equal(fa.masks, fb.masks)
    a.close()
    b.close()
