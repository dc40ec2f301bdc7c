"""console.nav.lens: the camera's projection, and that the renderer uses exactly it."""

import math

import numpy as np
import pytest

from backend_sim.camera import Camera
from console.nav.airway import Airway
from console.nav.lens import Lens, camera_frame, image_angle, to_camera


@pytest.mark.parametrize("distortion", [0.0, 0.5, 1.0])
def test_ray_and_project_are_inverse_inside_the_image_circle(distortion):
    lens = Lens(120.0, distortion)
    rng = np.random.default_rng(3)
    xy = rng.uniform(-1, 1, size=(500, 2))
    xy = xy[np.hypot(xy[:, 0], xy[:, 1]) < 0.999]
    rays = lens.ray(xy)
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0)
    assert np.allclose(lens.project(rays), xy, atol=1e-9)
    assert np.allclose(lens.project(rays * 7.5), xy, atol=1e-9)  # points, not only directions


def test_f_theta_radius_is_proportional_to_the_angle_and_the_pinhole_to_its_tangent():
    theta = np.radians([5.0, 20.0, 40.0, 59.0])
    v = np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)], axis=1)
    assert np.allclose(Lens(120.0, 1.0).project(v)[:, 0], theta / math.radians(60.0))
    assert np.allclose(Lens(120.0, 0.0).project(v)[:, 0], np.tan(theta) / math.tan(math.radians(60.0)))


def test_outside_the_field_of_view_and_behind_is_nan():
    lens = Lens()
    off = math.radians(61.0)
    xy = lens.project(np.array([[math.sin(off), 0, math.cos(off)], [0, 0, -1.0], [0, 0.1, 1.0]]))
    assert np.isnan(xy[:2]).all() and np.isfinite(xy[2]).all()
    assert list(lens.in_view(np.array([[math.sin(off), 0, math.cos(off)], [0, 0.1, 1.0]]))) == [False, True]


def test_image_up_is_the_tip_up_and_angles_run_clockwise_from_it():
    d, up = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
    v = to_camera([0, 0, 0], d, up, np.array([[0, 1.0, 5.0], [-1.0, 0, 5.0], [0, -1.0, 5.0]]))
    xy = Lens().project(v)
    assert xy[0, 1] < 0 and abs(xy[0, 0]) < 1e-12  # toward up: the image's top (y is down)
    assert image_angle(xy[0]) == pytest.approx(0.0)
    assert image_angle(xy[1]) == pytest.approx(90.0)  # d × up is the image's right
    assert abs(image_angle(xy[2])) == pytest.approx(180.0)


def test_bad_poses_and_lenses_are_refused():
    with pytest.raises(ValueError, match="parallel"):
        camera_frame([0, 0, 1], [0, 0, 2])
    with pytest.raises(ValueError, match="direction"):
        camera_frame([0, 0, 0], [0, 1, 0])
    with pytest.raises(ValueError, match="finite"):
        to_camera([np.nan, 0, 0], [0, 0, 1], [0, 1, 0], [0, 0, 1])
    with pytest.raises(ValueError, match="fov_deg"):
        Lens(180.0)
    with pytest.raises(ValueError, match="distortion"):
        Lens(120.0, 1.5)


def test_the_renderer_casts_its_rays_and_projects_through_the_same_lens():
    cam = Camera(Airway.load(), width=200, height=160, fov_deg=100.0, distortion=0.7, internal=64)
    n = cam.internal
    c = (np.arange(n) + 0.5) / n * 2.0 - 1.0
    x, y = np.meshgrid(c, c)
    xy = np.stack([x.ravel()[cam._pixels], y.ravel()[cam._pixels]], axis=1)
    assert np.allclose(cam._rays.T, Lens(100.0, 0.7).ray(xy), atol=1e-6)
    pose = (np.array([0.0, 0.0, 60.0]), np.array([0.0, 0.1, 1.0]), np.array([0.0, 1.0, 0.0]))
    points = np.array([[3.0, -2.0, 80.0], [0.0, 5.0, 70.0]])
    expect = Lens(100.0, 0.7).to_pixels(Lens(100.0, 0.7).project(to_camera(*pose, points)), 200, 160)
    assert np.allclose(cam.project(*pose, points), expect)
