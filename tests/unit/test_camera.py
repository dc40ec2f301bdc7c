"""The camera renderer: geometry against the phantom's lumen, what the image shows where, and its errors."""

import math

import cv2
import numpy as np
import pytest

from backend_sim import camera as camera_module
from backend_sim.camera import CONE, OUTSIDE, RENDERERS, SPHERE, Camera, _pose, encode_jpeg, sample_views, view_along
from console.nav.airway import Airway, Nodule

ANTERIOR = np.array([0.0, 1.0, 0.0])
DOWN = np.array([0.0, 0.0, 1.0])


@pytest.fixture(scope="module")
def airway():
    return Airway.load()


@pytest.fixture(scope="module")
def cam(airway):
    return Camera(airway)


def carina_view(airway):
    node = airway.branch("trachea").points[-1]
    return node - 15.0 * DOWN, DOWN, ANTERIOR


def gray(img):
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(float)


def window(img, xy, half=6):
    x, y = int(round(xy[0])), int(round(xy[1]))
    return gray(img)[y - half: y + half + 1, x - half: x + half + 1].mean()


def opening_pixels(cam, airway, pose):
    """Where a point 20 mm down each main bronchus projects: inside its dark opening."""
    node = airway.branch("trachea").points[-1]
    return {n: cam.project(*pose, node + 20.0 * airway.branch(n).direction) for n in ("RMB", "LMB")}


def test_frames_are_deterministic_and_sized(airway, cam):
    pose = carina_view(airway)
    a = cam.render(*pose)
    assert a.shape == (400, 400, 3) and a.dtype == np.uint8
    assert np.array_equal(a, cam.render(*pose))
    assert np.array_equal(a, Camera(airway).render(*pose))


def test_the_native_resolution_is_nearer_a_supersampled_frame_than_the_upscaled_one(airway, cam):
    # 400 rays per side (render_size = width: no upscaling) against the default 160 scaled up, both measured
    # against 800 rays per side averaged down to 400: the stair-stepped opening edges are what differ
    pose = carina_view(airway)
    reference = gray(cv2.resize(Camera(airway, 800, 800, internal=800).render(*pose), (400, 400),
                                interpolation=cv2.INTER_AREA))
    errors = {n: np.abs(gray(c.render(*pose)) - reference)
              for n, c in ((160, cam), (400, Camera(airway, internal=400)))}
    assert errors[400].mean() < 0.6 * errors[160].mean()
    assert np.percentile(errors[400], 99) < 0.6 * np.percentile(errors[160], 99)
    assert errors[400].mean() < 1.0  # and the same picture: a gray level off on average


def test_frames_change_as_the_tip_moves_and_turns(airway, cam):
    p, d, u = carina_view(airway)
    a = cam.render(p, d, u)
    moved = cam.render(p + 3.0 * DOWN, d, u)
    turned = cam.render(p, d + np.array([0.2, 0.0, 0.0]), u)
    assert np.abs(a.astype(int) - moved).mean() > 3
    assert np.abs(a.astype(int) - turned).mean() > 3


@pytest.mark.parametrize("renderer", ["c", "numpy"])
def test_wall_hits_lie_on_the_phantom_lumen_boundary(airway, cam, renderer):
    # Just before the hit the ray is inside the lumen (Airway.inside), just after it is not.
    for pose in (carina_view(airway), view_along(airway, "RMB", 8.0), view_along(airway, "RB2", 3.0)):
        o, R = _pose(*pose)
        tr = cam._trace(o, R) if renderer == "numpy" else cam._trace_compiled(o, R)[0]
        hit = (tr.kind == CONE) | (tr.kind == SPHERE)
        rays = cam._rays.T[hit] @ R.T
        before = airway.inside(o + rays * (tr.t[hit, None] - 0.05))
        after = airway.inside(o + rays * (tr.t[hit, None] + 0.05))
        assert hit.mean() > 0.9
        assert before.mean() > 0.999 and (~after).mean() > 0.999


def test_main_bronchi_openings_are_dark_where_their_directions_point(airway, cam):
    pose = carina_view(airway)
    img = cam.render(*pose)
    openings = opening_pixels(cam, airway, pose)
    # Patient's right on the image's right with anterior up, looking caudally.
    assert openings["RMB"][0] > 200 > openings["LMB"][0]
    yy, xx = np.mgrid[0:400, 0:400]
    rho = np.hypot(xx - 199.5, yy - 199.5) / 200
    ring = gray(img)[(rho > 0.8) & (rho < 0.9)].mean()  # the near tracheal wall
    for name, xy in openings.items():
        assert window(img, xy) < 0.5 * ring, name


def test_rolling_the_camera_rotates_the_image(airway, cam):
    p, d, u = carina_view(airway)
    right = np.cross(d, u)
    a = cam.render(p, d, u)
    rolled = cam.render(p, d, right)  # what was on the right is now at the top
    assert np.abs(np.rot90(a).astype(int) - rolled).mean() < 2.0
    assert np.abs(a.astype(int) - rolled).mean() > 10
    for name, xy in opening_pixels(cam, airway, (p, d, right)).items():
        assert window(rolled, xy) < window(a, xy) - 20, name  # the opening moved there


def test_forceps_show_only_when_protruding_and_enter_lower_right(airway, cam):
    pose = view_along(airway, "BI", 4.0)
    bare = cam.render(*pose)
    assert np.array_equal(bare, cam.render(*pose, forceps_protrusion_mm=0.0, jaw_opening_mm=10.0))
    out = cam.render(*pose, forceps_protrusion_mm=8.0)
    changed = np.abs(out.astype(int) - bare).sum(axis=2) > 30
    assert changed.mean() > 0.01
    ys, xs = np.nonzero(changed)
    assert xs.mean() > 220 and ys.mean() > 220
    opened = cam.render(*pose, forceps_protrusion_mm=8.0, jaw_opening_mm=15.0)
    assert np.abs(opened.astype(int) - out).sum(axis=2).max() > 100


def test_lens_maps_the_axis_to_the_centre_and_the_half_fov_to_the_rim(airway, cam):
    p, d, u = carina_view(airway)
    assert np.allclose(cam.project(p, d, u, p + 10 * d), [200, 200])
    off = math.radians(59.9)  # toward the image's top: along up
    xy = cam.project(p, d, u, p + 10 * (math.cos(off) * d + math.sin(off) * u))
    assert np.allclose(xy, [200, 200 - 200 * 59.9 / 60], atol=0.01)  # equidistant: radius ∝ angle
    assert np.isnan(cam.project(p, d, u, p - d)).all()


def test_lens_against_the_wall_is_a_red_out(airway, cam):
    o, R = _pose(np.array([12.0, 0.0, 60.0]), DOWN, ANTERIOR)  # the trachea is 9 mm in radius
    assert (cam._trace(o, R).kind == OUTSIDE).all()
    img = cam.render(np.array([12.0, 0.0, 60.0]), DOWN, ANTERIOR)
    centre = img[200, 200].astype(int)
    assert centre[2] > 2 * centre[1]


def test_nodule_is_seen_down_the_airway_that_ends_in_it(airway, cam):
    b = airway.branch(airway.nodule.branch)
    pose = (b.point_at(b.length - 6.0), b.direction, ANTERIOR)
    x, y = np.round(cam.project(*pose, airway.nodule.center)).astype(int)
    img = cam.render(*pose)
    elsewhere = Nodule(airway.nodule.center + np.array([0.0, 0.0, 200.0]), airway.nodule.radius, b.id)
    without = Camera(Airway(airway.branches, elsewhere)).render(*pose)
    assert window(img, (x, y), 4) > window(without, (x, y), 4) + 60  # the airway's open end is dark
    blue, green, red = img[y, x].astype(int)
    assert blue > 0.8 * red  # pale grey-white, not mucosa red


def test_jpeg_round_trip(airway, cam):
    img = cam.render(*carina_view(airway))
    jpeg = encode_jpeg(img, quality=80)
    assert jpeg[:2] == b"\xff\xd8"
    back = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert back.shape == img.shape
    assert np.abs(back.astype(int) - img).mean() < 4


@pytest.mark.parametrize("position, direction, up, message", [
    ((0, 0, 60), (0, 0, 0), (0, 1, 0), "direction must not be zero"),
    ((0, 0, 60), (0, 0, 1), (0, 0, 2), "not parallel to direction"),
    ((0, 0, 60), (0, 0, 1), (0, 0, 0), "not parallel to direction"),
    ((0, math.nan, 60), (0, 0, 1), (0, 1, 0), "position must be 3 finite numbers"),
    ((0, 0), (0, 0, 1), (0, 1, 0), "position must be 3 finite numbers"),
])
def test_bad_poses_are_refused_clearly(cam, position, direction, up, message):
    with pytest.raises(ValueError, match=message):
        cam.render(position, direction, up)


@pytest.mark.parametrize("internal", [160, 400])
def test_the_compiled_renderer_draws_the_numpy_renderers_frames(airway, internal):
    # Same poses (the sample views: trachea, carina, right main, segmental, forceps open), same frame: the
    # compiled one computes in its own order, so a ray grazing an edge may land on the other side of it.
    c, py = Camera(airway, internal=internal, renderer="c"), Camera(airway, internal=internal, renderer="numpy")
    for name, view in sample_views(airway).items():
        a, b = c.render(**view).astype(int), py.render(**view).astype(int)
        diff = np.abs(a - b).max(axis=2)
        # rounding: a gray level off on a few % of the pixels (more with OpenCV 4.9's remap and phase)
        assert diff.mean() < 0.05 and (diff > 2).mean() < 1e-4, (name, diff.mean(), (diff > 2).mean())
        o, R = _pose(view["position"], view["direction"], view["up"])
        tc, tn = c._trace_compiled(o, R)[0], py._trace(o, R)
        wall_c, wall_n = (tc.kind == CONE) | (tc.kind == SPHERE), (tn.kind == CONE) | (tn.kind == SPHERE)
        # where a tube meets its division's sphere both give the same wall point: either may win
        same = (tc.kind == tn.kind) | (wall_c & wall_n)
        assert same.mean() > 0.9999, name
        hit = same & wall_n
        assert np.abs(tc.t[hit] - tn.t[hit]).max() < 1e-3 * max(1.0, float(tn.t[hit].max())), name


def test_the_install_compiled_the_renderer(airway):
    # the suite needs a C compiler (tests/system_packages.sh installs gcc before the venv is set up)
    assert RENDERERS[0] == "c", "backend_sim._camkernel was not built: is gcc there? then `make setup` again"
    with pytest.raises(ValueError, match="renderer 'opengl': this install has"):
        Camera(airway, renderer="opengl")


def test_the_compiled_tracer_refuses_tables_that_point_outside_themselves(airway):
    k = camera_module._camkernel
    P, i32 = 16, lambda x: np.asarray(x, np.int32)  # noqa: E731
    rays = np.zeros((3, P), np.float32)
    rays[2] = 1.0
    rows, texture = np.zeros((2, 24)), np.zeros((4, 4, 4), np.float32)
    outs = [np.empty(P, np.float32), np.empty(P, np.int8), np.empty((P, 3), np.float32), np.empty(P, np.float32),
            np.empty(P, np.float32)]

    def trace(cones=(0,), exits=(), thresholds=(), exit_off=(0, 0), rows=rows):
        k.trace(rays, rows, i32([0, len(cones)]), i32(cones), i32([0, 0]), i32([]), i32(exit_off),
                i32(exits).reshape(-1, 3), np.asarray(thresholds, float), texture, 10.0, 1.0, 1.0, *outs)

    trace()  # a degenerate cone of radius 0: every ray leaves at once
    assert set(outs[1]) <= {0, 1, 2, 3}
    with pytest.raises(ValueError, match="out of range"):
        trace(cones=(5,))  # a branch the rows do not have
    with pytest.raises(ValueError, match="out of range"):
        trace(exits=[(0, 0, 3)], thresholds=[1.0], exit_off=(0, 1))  # an exit into a stage that does not exist
    with pytest.raises(ValueError, match="out of range"):
        trace(cones=())  # a stage without a cone
    with pytest.raises(ValueError, match="rows: expected"):
        trace(rows=np.zeros((2, 23)))
    # an exit back into its own stage: every ray would go round for ever; each stops after 64 stages
    tube = np.zeros((1, 24))
    tube[0, [2, 5, 6, 8, 9, 10, 11]] = -10.0, 1.0, 10.0, 5.0, 100.0, -25.0, 1.0  # a, u, h0, r0, length, C, 1 + k²
    trace(rows=tube, exits=[(0, 0, 0)], thresholds=[-1e9], exit_off=(0, 1))
    assert (outs[1] == 0).all() and (outs[0] > 80.0).all()  # out through the open end, 90 mm on


def test_a_frame_traced_on_two_threads_is_the_frame_traced_on_one(airway):
    one, two = Camera(airway, internal=400, threads=1), Camera(airway, internal=400, threads=2)
    for name, view in sample_views(airway).items():  # the forceps too (the last view): their capsules in parts
        assert np.array_equal(one.render(**view), two.render(**view)), name
    with pytest.raises(ValueError, match="threads must be at least 1, not 0"):
        Camera(airway, threads=0)


def test_the_avx2_build_runs_here_and_draws_the_sse2_builds_frames(airway):
    # This processor has AVX2 and FMA, so the install must have built the wide walk and picked it.
    flags = set(open("/proc/cpuinfo").read().split())
    assert camera_module.WIDE == ({"avx2", "fma"} <= flags)
    wide, plain = Camera(airway, internal=400), Camera(airway, internal=400, wide=False)
    assert wide.wide == camera_module.WIDE and not plain.wide  # without AVX2 both are the SSE2 build
    for name, view in sample_views(airway).items():
        a, b = wide.render(**view).astype(int), plain.render(**view).astype(int)
        diff = np.abs(a - b).max(axis=2)
        # FMA rounds once where SSE2 rounds twice, and the tone curve is computed, not OpenCV's
        assert diff.mean() < 0.05 and (diff > 2).mean() < 1e-4, (name, diff.mean(), (diff > 2).mean())


def test_the_compiled_tone_curve_is_the_formula_and_refuses_bad_arrays():
    k, rng = camera_module._camkernel, np.random.default_rng(3)
    P = 5000
    albedo = rng.uniform(0, 1, (P, 3)).astype(np.float32)
    irradiance = (10.0 ** rng.uniform(-7, 0, P)).astype(np.float32)
    cos_inc = rng.uniform(0, 1, P).astype(np.float32)
    if not camera_module.WIDE:  # built for AVX2 only: elsewhere it says so, and the camera uses OpenCV's
        with pytest.raises(RuntimeError, match="no AVX2"):
            k.tone(albedo, irradiance, cos_inc, 1.0, 0.45, 60.0, np.empty_like(albedo))
        return
    albedo[:10], irradiance[10:20], cos_inc[20:30], cos_inc[30:40] = 0, 0, 0, 1  # the edges: no light, grazing, facing
    for gain, shine, sharpness in ((300.0, 0.45, 60.0), (3.0, 0.8, 8.0)):
        e = gain * irradiance.astype(float)
        exact = (1 - np.exp(-albedo * e[:, None])) ** (1 / 2.2) + (shine * cos_inc.astype(float) ** sharpness
                                                                    * np.minimum(1, 0.5 * e))[:, None]
        bgr = np.empty_like(albedo)
        k.tone(albedo, irradiance, cos_inc, gain, shine, sharpness, bgr)
        assert np.abs(bgr - exact).max() < 1e-6  # OpenCV's exp and pow are 3e-4 off
    with pytest.raises(ValueError, match="albedo: expected 15000 values"):
        k.tone(albedo[:-1], irradiance, cos_inc, 1.0, 0.45, 60.0, bgr)
    with pytest.raises(ValueError, match="bgr: expected 15000 values of format 'f'"):
        k.tone(albedo, irradiance, cos_inc, 1.0, 0.45, 60.0, np.empty((P, 3)))


def test_the_compiled_composer_refuses_a_pixel_outside_the_image():
    k = camera_module._camkernel
    bgr, image = np.ones((3, 3), np.float32), np.zeros((4, 3), np.float32)
    k.compose(bgr, np.int32([0, 2, 3]), image)
    assert image[:, 0].tolist() == [1, 0, 1, 1]
    for pixels in ([0, 4, 1], [-1, 0, 1]):
        with pytest.raises(ValueError, match="pixels: -?\\d+ is outside the image's 4"):
            k.compose(bgr, np.int32(pixels), np.zeros((4, 3), np.float32))
    with pytest.raises(ValueError, match="image: expected N x 3 float32"):
        k.compose(bgr, np.int32([0, 1, 2]), np.zeros(10, np.float32))


def test_bad_camera_settings_are_refused(airway):
    with pytest.raises(ValueError, match="fov_deg"):
        Camera(airway, fov_deg=180)
    with pytest.raises(ValueError, match="distortion"):
        Camera(airway, distortion=1.5)
