"""The bronchoscope's camera: the endoluminal view rendered from the true tip pose by ray casting the
airway phantom (console.nav.airway). numpy and OpenCV, the ray casting also compiled
(backend_sim/_camkernel.c, `RENDERERS`); Qt-free.

Geometry. The lumen near the camera is the union of the branches' tapered tubes (a cone clipped to
its segment's slab) and one sphere at every division (the phantom's rounded joints). A ray leaves
the camera inside that union; the wall it sees is where it leaves the union for good: where its
interval in one shape ends without another shape's interval covering that point. A ray that leaves
through an open tube end (the lumen goes on beyond the modelled depth) sees darkness.

Camera frame and lens: console.nav.lens, the one definition the console's overlays share (x right in
the image, y down, z the view direction; the generalized fisheye r ∝ tan(kθ)/k, k = 1 − distortion,
default the equidistant f-θ lens of wide-angle endoscopes). The field of view spans the inscribed
image circle, and the corners outside it are black, as on a bronchoscope monitor. Per-pixel ray
directions are computed once, with the lens folded in, so a frame needs no remap.

Light: the scope's own light at the lens, E ∝ albedo · cos(incidence) / depth², tone mapped
(1 − e^−E, then display gamma) so the near wall is not burnt out and depth still reads.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from console.nav.airway import Airway
from console.nav.lens import Lens, camera_frame, check_position, to_camera

try:
    from backend_sim import _camkernel
except ImportError:  # built without a C compiler: the numpy renderer
    _camkernel = None

RENDERERS = ("c", "numpy") if _camkernel is not None else ("numpy",)  # the ray casters built here
NUMPY_RENDER_SIZE = 160  # rays per side the numpy renderer casts live (scaled up): native costs it ~4x
RENDER_THREADS = min(2, os.cpu_count() or 1)  # threads the compiled renderer traces a frame's rays on
WIDE = bool(_camkernel and _camkernel.WIDE)  # the compiled walk's AVX2 build runs on this processor
SHINE, SHARPNESS = 0.45, 60  # the wet mucosa's glint: its strength and cos(incidence)'s power


def default_render_size(width: int, height: int) -> int:
    """Rays per side for a live frame: native with the compiled renderer, NUMPY_RENDER_SIZE without it."""
    return max(width, height) if RENDERERS[0] == "c" else NUMPY_RENDER_SIZE

TEXEL_MM = 0.1  # mucosa texture resolution on the wall
TEXTURE_SIZE = 512  # texels per side; the texture tiles every 51.2 mm
RING_PERIOD_MM = 5.5  # tracheal cartilage rings (16-20 over the trachea)
MEMBRANOUS_HALF_ANGLE = math.radians(55.0)  # posterior wall without cartilage
CHANNEL_OFFSET_MM = (1.3, 1.3)  # working channel in the camera frame: lower right of the image
FORCEPS_RADIUS_MM = 0.9  # Ø 1.8 mm forceps
JAW_LENGTH_MM = 2.5
JAW_STROKE_MM = 15.0  # the jaw drive's stroke (docs/protocol.md) ...
JAW_FULL_OPEN_DEG = 45.0  # ... opens each jaw by up to this much
RED_OUT_BGR = (40, 55, 170)  # the lens pressed against the mucosa
DEPTH_RADII = 12.0  # how far to model the tree, in lumen radii at the camera (see Camera._nearby)
JOINT_SLACK = 1.001  # a division's sphere is this much wider than its parent's end: no cracks at the joint
AGC_TARGET = 1.0  # exposure (before the albedo) of the brightest tenth of the wall


@dataclass
class _Trace:
    """Where each internal pixel's ray ends: depth t (mm) and what it meets there."""

    t: np.ndarray  # (P,) float32
    kind: np.ndarray  # (P,) int8: OPEN, CONE, SPHERE or OUTSIDE
    shape: np.ndarray  # (P,) branch id of the cone, or of the branch ending at the sphere's division; None from the compiled tracer, which shades in C


OPEN, CONE, SPHERE, OUTSIDE = 0, 1, 2, 3


class Camera:
    """Renders (height, width, 3) uint8 BGR frames of the airway seen from a tip pose."""

    def __init__(self, airway: Airway, width: int = 400, height: int = 400, fov_deg: float = 120.0,
                 distortion: float = 1.0, internal: int = NUMPY_RENDER_SIZE, depth_mm: float = 70.0,
                 exposure: float = 60.0, seed: int = 7, renderer: str = RENDERERS[0], threads: int = RENDER_THREADS,
                 wide: bool = True):
        self.lens = Lens(fov_deg, distortion)  # validates both
        if renderer not in RENDERERS:
            raise ValueError(f"renderer {renderer!r}: this install has {', '.join(RENDERERS)}")
        self.renderer = renderer
        if width < 16 or height < 16 or internal < 16:
            raise ValueError("width, height and internal must be at least 16 pixels")
        self.airway = airway
        self.width, self.height = int(width), int(height)
        self.internal = int(internal)
        self.depth_mm = float(depth_mm)
        self.exposure = float(exposure)
        rays, self._pixels = self._lens_rays(self.internal)
        self._rays = np.ascontiguousarray(rays.T)  # (3, P): the stages multiply shapes × rays
        self._circle = self._circle_mask(self.width, self.height)
        self._texture = _mucosa_texture(seed)
        self.threads = int(threads) if renderer == "c" else 1
        # the compiled walk's AVX2 build where this processor has it; False: its SSE2 build (a baseline)
        self.wide = bool(wide and renderer == "c" and WIDE)
        if renderer == "c":
            if threads < 1:
                raise ValueError(f"threads must be at least 1, not {threads}")
            # a part of the rays traced, shaded and toned on each thread
            self._bounds = np.linspace(0, self._rays.shape[1], threads + 1).astype(int)
            self._ray_parts = [np.ascontiguousarray(self._rays[:, a:b]) for a, b in zip(self._bounds, self._bounds[1:])]
            self._pool = ThreadPoolExecutor(threads - 1, "camera") if threads > 1 else None
            self._pixels32 = self._pixels.astype(np.int32)
            # four floats a texel: one load each
            self._texture4 = np.ascontiguousarray(np.dstack([self._texture, np.zeros(self._texture.shape[:2], np.float32)]))
        self._prepare_branches()

    # -- lens (console.nav.lens: the one definition the console's overlays use too) -----------------

    def _lens_rays(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Unit ray directions (camera frame) of the n×n internal pixels inside the image circle, and
        those pixels' flat indices."""
        c = (np.arange(n) + 0.5) / n * 2.0 - 1.0
        x, y = np.meshgrid(c, c)
        inside = np.hypot(x, y) <= 1.0
        rays = self.lens.ray(np.stack([x[inside], y[inside]], axis=-1))
        return np.ascontiguousarray(rays, dtype=np.float32), np.flatnonzero(inside)

    def _circle_mask(self, w: int, h: int) -> np.ndarray:
        """255 inside the image circle, 0 in the black corners; (h, w, 3) uint8 to mask a frame with."""
        yy, xx = np.mgrid[0:h, 0:w]
        inside = np.hypot((xx + 0.5) / w * 2 - 1, (yy + 0.5) / h * 2 - 1) <= 1.0
        return np.repeat((255 * inside).astype(np.uint8)[..., None], 3, axis=2)

    def project(self, position, direction, up, points) -> np.ndarray:
        """Output-image pixel coordinates (x, y) of world points (..., 3) seen from a pose; NaN for
        points behind the lens or outside the field of view."""
        xy = self.lens.project(to_camera(position, direction, up, points))
        return self.lens.to_pixels(xy, self.width, self.height)

    # -- the tree near the camera --------------------------------------------------------------

    def _prepare_branches(self):
        """Per branch: one cone from its first to its last point (the phantom's branches are straight),
        the sphere at its distal division, the texture frame (φ = 0 posterior) and the arc length at
        its start, so that the texture runs on from parent to child."""
        bs = self.airway.branches
        self._a = np.array([b.points[0] for b in bs])
        self._end = np.array([b.points[-1] for b in bs])
        self._len = np.linalg.norm(self._end - self._a, axis=1)
        self._u = (self._end - self._a) / self._len[:, None]
        self._r0 = np.array([b.radii[0] for b in bs])
        self._r_end = np.array([b.radii[-1] for b in bs])
        self._k = (self._r_end - self._r0) / self._len
        # A child tube can stick out of its parent's wall up to about its radius before the division.
        self._margin = np.array([1.5 * max((self._r0[c] for c in b.children), default=0.0) for b in bs])
        posterior, left = np.array([0.0, -1.0, 0.0]), np.array([1.0, 0.0, 0.0])
        e1 = posterior - (self._u @ posterior)[:, None] * self._u
        weak = np.linalg.norm(e1, axis=1) < 0.3  # an airway heading straight back or forward
        e1[weak] = left - (self._u[weak] @ left)[:, None] * self._u[weak]
        self._e1 = e1 / np.linalg.norm(e1, axis=1, keepdims=True)
        self._e2 = np.cross(self._u, self._e1)
        self._s_start = np.zeros(len(bs))
        for b in bs:  # parents come first
            if b.parent is not None:
                self._s_start[b.id] = self._s_start[b.parent] + self._len[b.parent]
        self._ringed = np.array([b.kind in ("trachea", "main") for b in bs])

    def _nearby(self, position: np.ndarray) -> tuple[int, set[int]]:
        """The branch the camera is in, and every branch that starts within reach of the camera along
        the tree (up and down): depth_mm, or less in a narrow airway, where walls beyond DEPTH_RADII
        lumen radii get under 1/DEPTH_RADII² of the near wall's light and show black anyway."""
        near = self.airway.nearest(position)
        here, s = int(near.branch), float(near.s)
        depth = min(self.depth_mm, DEPTH_RADII * float(near.radius))
        bs = self.airway.branches
        reach = {here}

        def down(b: int, start: float):
            if start <= depth:
                reach.add(b)
                for c in bs[b].children:
                    down(c, start + self._len[b])

        for c in bs[here].children:
            down(c, self._len[here] - s)
        child, to_joint = here, s  # up the tree: the division at child's start is to_joint away
        while bs[child].parent is not None and to_joint <= depth:
            p = bs[child].parent
            reach.add(p)
            for sibling in bs[p].children:
                if sibling != child:
                    down(sibling, to_joint)
            child, to_joint = p, to_joint + self._len[p]
        return here, reach

    # -- ray casting ---------------------------------------------------------------------------

    def _stage_rules(self, here: int, reach: set[int]):
        """The first stage, and the stages a ray goes on into from it, as (cones, spheres, exits, up):
        the first holds the camera's branch, its children, its parent and siblings. `exits` are the
        branches through whose far end (or wall near it, where their children may stick out) a ray
        goes on into the stage of that branch and its children (`down_stage`); `up` the branch through
        whose near end it goes on into the stage of that branch's parent and siblings (`up_stage`)."""
        bs = self.airway.branches

        def inner(b: int) -> list[int]:
            return [c for c in bs[b].children if c in reach]

        def joint(b: int) -> list[int]:  # the division's sphere, once every child tube is there
            kids = bs[b].children
            return [b] if kids and all(c in reach for c in kids) else []

        def down_stage(c):  # a branch, its children and its division
            return [c] + inner(c), joint(c), [x for x in inner(c) if inner(x)], None

        def up_stage(c):  # a branch, its parent and siblings, and the division between them
            p = bs[c].parent
            siblings = [x for x in inner(p) if x != c]
            up = p if bs[p].parent is not None and bs[p].parent in reach else None
            return [c, p] + siblings, joint(p), [x for x in siblings if inner(x)], up

        cones, spheres, exits, up = down_stage(here)
        if bs[here].parent is not None and bs[here].parent in reach:
            more, spheres_up, siblings, up = up_stage(here)
            cones, spheres, exits = cones + more[1:], spheres + spheres_up, exits + siblings
        return (cones, spheres, exits, up), down_stage, up_stage

    def _near_division(self, h_end: np.ndarray, c: int, up: bool) -> np.ndarray:
        """Whether rays that leave through branch c's tube at axial position h_end go on: down, beyond
        its last margin before the division; up, within 1.5 radii of its parent's end."""
        return h_end < self._up_threshold(c) if up else h_end > self._down_threshold(c)

    def _down_threshold(self, c: int) -> float:
        return float(self._len[c] - self._margin[c])

    def _up_threshold(self, c: int) -> float:
        return float(1.5 * self._r_end[self.airway.branches[c].parent])

    def _trace(self, o: np.ndarray, R: np.ndarray) -> _Trace:
        """Follow every ray through the lumen, division by division, from the first stage; a ray that
        leaves through an exit goes on to that exit's stage, starting where it left. Each stage has a
        handful of shapes and only the rays still travelling, so the cost follows what is seen, not the
        tree's size."""
        here, reach = self._nearby(o)
        first_stage, down_stage, up_stage = self._stage_rules(here, reach)
        f32 = np.float32
        frame = {"a": ((self._a - o) @ R).astype(f32), "u": (self._u @ R).astype(f32),
                 "end": ((self._end - o) @ R).astype(f32)}
        P = self._rays.shape[1]
        result = _Trace(t=np.zeros(P, f32), kind=np.full(P, OPEN, np.int8), shape=np.zeros(P, np.int64))
        stages = [(*first_stage, np.arange(P), np.zeros(P, f32))]
        first = True
        while stages:
            cones, spheres, exits, up, pix, t0 = stages.pop()
            t, kind, shape, h_end = self._stage(self._rays[:, pix], t0, cones, spheres, frame, first)
            first = False
            goes_on = np.zeros(len(pix), bool)
            routes = [(c, False, down_stage) for c in exits] + ([(up, True, up_stage)] if up is not None else [])
            for c, upward, stage in routes:
                into = (kind <= CONE) & (shape == c) & self._near_division(h_end, c, upward) & ~goes_on
                if into.any():
                    goes_on |= into
                    stages.append((*stage(c), pix[into], t[into] * f32(0.9999) - f32(1e-4)))
            done = ~goes_on
            result.t[pix[done]], result.kind[pix[done]], result.shape[pix[done]] = t[done], kind[done], shape[done]
        return result

    def _trace_compiled(self, o: np.ndarray, R: np.ndarray):
        """_trace and _wall in backend_sim._camkernel: the branches and the stages a ray may pass through
        as tables in the camera frame, every ray walked and shaded in C. Returns the trace, albedo,
        irradiance and cos(incidence) of every ray (zero where no wall is hit)."""
        here, reach = self._nearby(o)
        first_stage, down_stage, up_stage = self._stage_rules(here, reach)
        index, tables, queue = {("first", here): 0}, [first_stage], [first_stage]
        cone_off, cones, sphere_off, spheres, exit_off, exit_rows, thresholds = [0], [], [0], [], [0], [], []
        while queue:  # breadth first: every stage a ray can reach, each once
            st_cones, st_spheres, st_exits, st_up = queue.pop(0)
            cones += st_cones
            spheres += st_spheres
            routes = [(c, 0, ("down", c), down_stage, self._down_threshold(c)) for c in st_exits]
            if st_up is not None:
                routes.append((st_up, 1, ("up", st_up), up_stage, self._up_threshold(st_up)))
            for c, upward, key, rule, threshold in routes:
                if key not in index:
                    index[key] = len(tables)
                    tables.append(rule(c))
                    queue.append(tables[-1])
                exit_rows.append((c, upward, index[key]))
                thresholds.append(threshold)
            cone_off.append(len(cones))
            sphere_off.append(len(spheres))
            exit_off.append(len(exit_rows))
        a, u, centre = (self._a - o) @ R, self._u @ R, (self._end - o) @ R
        h0, kk, C = self._cone_terms(a, u, slice(None))
        rows = np.column_stack([a, u, h0, self._k, self._r0, self._len, C, kk, centre,
                                np.einsum("ij,ij->i", centre, centre) - (self._r_end * JOINT_SLACK) ** 2,
                                self._e1 @ R, self._e2 @ R, self._s_start, self._ringed])
        i32 = lambda x: np.asarray(x, np.int32)  # noqa: E731
        P = self._rays.shape[1]
        t, kind = np.empty(P, np.float32), np.empty(P, np.int8)
        albedo, irradiance, cos_inc = np.empty((P, 3), np.float32), np.empty(P, np.float32), np.empty(P, np.float32)
        scene = (np.ascontiguousarray(rows), i32(cone_off), i32(cones), i32(sphere_off), i32(spheres), i32(exit_off),
                 i32(exit_rows).reshape(-1, 3), np.asarray(thresholds, float), self._texture4, 1 / TEXEL_MM,
                 2 * math.pi / RING_PERIOD_MM, MEMBRANOUS_HALF_ANGLE)
        self._in_parts(lambda k, a, b: _camkernel.trace(self._ray_parts[k], *scene, t[a:b], kind[a:b], albedo[a:b],
                                                        irradiance[a:b], cos_inc[a:b], self.wide))
        return _Trace(t=t, kind=kind, shape=None), albedo, irradiance, cos_inc

    def _in_parts(self, work) -> None:
        """work(k, a, b) for each part k of the rays, [a, b), each on a thread of its own (the kernels
        leave the interpreter lock while they run)."""
        parts = [(k, a, b) for k, (a, b) in enumerate(zip(self._bounds, self._bounds[1:]))]
        others = [self._pool.submit(work, *part) for part in parts[1:]]
        work(*parts[0])
        for done in others:
            done.result()

    def _cone_terms(self, a: np.ndarray, u: np.ndarray, cones) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per cone (start a, axis u in the camera frame): the lens's axial position h0 along it, 1 + k²
        (k its taper) and the constant term of its quadric along a ray from the lens."""
        h0 = -np.einsum("ij,ij->i", a, u)
        k, r0 = self._k[cones], self._r0[cones]
        kk = 1.0 + k * k
        return h0, kk, np.einsum("ij,ij->i", a, a) - kk * h0 * h0 - 2 * r0 * k * h0 - r0 * r0

    def _stage(self, d, t0, cones, spheres, frame, first):
        """Per ray: where it leaves the union of these cones and spheres, starting from t0 inside it
        (or, for the first stage, at the lens: then a ray in no shape at all is OUTSIDE), what it
        leaves through, and the axial position there if that is a cone's (for open ends)."""
        mc = len(cones)
        a, u = frame["a"][cones], frame["u"][cones]
        c = frame["end"][spheres]
        prod = _times_rays(np.concatenate([u, -a, c]), d)  # d·u, d·(o − a), d·c
        du, dw, dc = prod[:mc], prod[mc:2 * mc], prod[2 * mc:]
        col = lambda x: np.asarray(x, np.float32)[:, None]
        h0, kk, C = (col(x) for x in self._cone_terms(a.astype(float), u.astype(float), cones))
        k, r0, length = col(self._k[cones]), col(self._r0[cones]), col(self._len[cones])
        A = np.maximum(1.0 - kk * du * du, np.float32(1e-6))
        B = dw - du * (kk * h0 + k * r0)
        disc = B * B - A * C
        root = np.sqrt(np.maximum(disc, 0.0))
        inv_a = 1.0 / A
        inv_du = 1.0 / np.where(np.abs(du) < 1e-7, np.float32(1e-7), du)
        s0, s1 = -h0 * inv_du, (length - h0) * inv_du
        t_in = np.maximum((-B - root) * inv_a, np.minimum(s0, s1))
        t_in[disc <= 0] = np.inf
        t_out = np.minimum((-B + root) * inv_a, np.maximum(s0, s1))
        if len(spheres):
            disc = dc * dc - col(np.einsum("ij,ij->i", c, c) - (self._r_end[spheres] * JOINT_SLACK) ** 2)
            root = np.sqrt(np.maximum(disc, 0.0))
            t_in = np.concatenate([t_in, np.where(disc > 0, dc - root, np.inf)])
            t_out = np.concatenate([t_out, dc + root])

        t = t0.copy()
        for _ in range(16):
            reached = np.where(t_in <= t + 1e-4, t_out, -np.inf)
            further = reached.max(axis=0)
            if not (further > t).any():
                break
            t = np.maximum(t, further)
        winner = reached.argmax(axis=0)
        cols = np.arange(d.shape[1])
        is_cone = winner < mc
        kind = np.where(is_cone, CONE, SPHERE).astype(np.int8)
        shape = np.where(is_cone, np.asarray(cones)[np.minimum(winner, mc - 1)],
                         np.asarray(spheres + [0])[np.maximum(winner - mc, 0)])
        h_end = np.where(is_cone, h0[np.minimum(winner, mc - 1), 0] + t * du[np.minimum(winner, mc - 1), cols], 0.0)
        wi = np.minimum(winner, mc - 1)
        open_end = is_cone & ((h_end >= length[wi, 0] - 1e-3) | (h_end <= 1e-3))
        kind[open_end] = OPEN
        if first:
            kind[further <= 0.0] = OUTSIDE
        return t, kind, shape, h_end

    # -- a frame -------------------------------------------------------------------------------

    def render(self, position, direction, up, forceps_protrusion_mm: float = 0.0,
               jaw_opening_mm: float = 0.0) -> np.ndarray:
        """The view from the lens at `position` (mm) looking along `direction`, with `up` (the roll)
        toward the top of the image. Both vectors are normalized, and `up` is made perpendicular to
        `direction`. The forceps show when they protrude beyond the tip."""
        o, R = _pose(position, direction, up)
        if not (math.isfinite(forceps_protrusion_mm) and math.isfinite(jaw_opening_mm)):
            raise ValueError("forceps_protrusion_mm and jaw_opening_mm must be finite")
        gain = self.exposure
        if self.renderer == "c":  # every ray shaded (zero light where no wall is hit): no gathering
            tr, albedo, irradiance, cos_inc = self._trace_compiled(o, R)
            hit = (tr.kind == CONE) | (tr.kind == SPHERE)
            if hit.any():
                gain = self._auto_exposure(irradiance[hit])
            bgr = np.empty_like(albedo)

            def tone(k, a, b):  # both leave the interpreter lock while they work
                if self.wide:
                    _camkernel.tone(albedo[a:b], irradiance[a:b], cos_inc[a:b], gain, SHINE, SHARPNESS, bgr[a:b])
                else:
                    bgr[a:b] = _tone(albedo[a:b], gain * irradiance[a:b], cos_inc[a:b])
            self._in_parts(tone)
        else:
            tr = self._trace(o, R)
            hit = (tr.kind == CONE) | (tr.kind == SPHERE)
            bgr = np.zeros((len(tr.t), 3), np.float32)
            if hit.any():
                albedo, irradiance, cos_inc = self._wall(self._rays[:, hit], tr.t[hit], tr.kind[hit], tr.shape[hit], o, R)
                gain = self._auto_exposure(irradiance)
                bgr[hit] = _tone(albedo, gain * irradiance, cos_inc)
        d = self._rays.T  # (P, 3) view
        self._shade_nodule(d, tr.t, hit | (tr.kind == OPEN), o, R, gain, bgr)
        if forceps_protrusion_mm > 0.0:
            self._shade_forceps(d, tr.t, forceps_protrusion_mm, jaw_opening_mm, gain, bgr)
        bgr[tr.kind == OUTSIDE] = np.float32(RED_OUT_BGR) / 255.0

        n = self.internal
        img = np.zeros((n * n, 3), np.float32)
        if self.renderer == "c":
            _camkernel.compose(bgr, self._pixels32, img)
        else:
            img[self._pixels] = bgr
        img = img.reshape(n, n, 3)
        if (n, n) != (self.height, self.width):
            img = cv2.resize(img, (self.width, self.height), interpolation=cv2.INTER_LINEAR)
        img = cv2.GaussianBlur(img, (3, 3), 0.8)  # the lens's softness; also hides the upscale's steps
        return cv2.bitwise_and(cv2.convertScaleAbs(img, alpha=255.0), self._circle)

    def _wall(self, d, t, kind, branch, o, R):
        """For rays d (3, n) meeting the wall at depth t: the mucosa's albedo (n, 3 BGR), the light it
        gets from the lens per unit of exposure (cos(incidence) · the light cone's cos / depth²), and
        cos(incidence)."""
        f32 = np.float32
        counts = np.bincount(branch, minlength=len(self._len))
        used = np.flatnonzero(counts)
        local = (np.cumsum(counts > 0) - 1)[branch]
        # Per branch hit, in the camera frame: start, axis, texture frame, division centre; one row
        # per quantity and one column per ray.
        table = np.vstack([((self._a[used] - o) @ R).T, (self._u[used] @ R).T, (self._e1[used] @ R).T,
                           (self._e2[used] @ R).T, ((self._end[used] - o) @ R).T, self._s_start[used],
                           self._r0[used], self._ringed[used]]).astype(f32)[:, local]
        a, u, e1, e2, centre = (table[i:i + 3] for i in range(0, 15, 3))
        s_start, r0, ringed = table[15], table[16], table[17]
        dot = lambda x, y: x[0] * y[0] + x[1] * y[1] + x[2] * y[2]
        p = d * t
        rel = p - a
        h = dot(rel, u)
        radial = np.where(kind == CONE, rel - h * u, p - centre)
        cos_inc = np.maximum(dot(radial, d), 0.0) / np.maximum(np.sqrt(dot(radial, radial)), f32(1e-6))
        irradiance = cos_inc * d[2] / np.maximum(t, f32(1.0)) ** 2

        # Texture on the wall: arc length along the airway, and arc from the posterior line, mirrored
        # at the anterior one so that it closes around without a seam.
        phi = cv2.phase(dot(rel, e1), dot(rel, e2)).ravel()
        phi = np.minimum(phi, f32(2 * np.pi) - phi)  # 0 posterior … π anterior
        s_mm = s_start + h
        albedo = _texture_at(self._texture, s_mm * f32(1 / TEXEL_MM), phi * r0 * f32(1 / TEXEL_MM))
        # Cartilage rings: raised pale bands, fading out on the posterior membranous wall.
        ringed = ringed * np.clip((phi - f32(MEMBRANOUS_HALF_ANGLE)) * f32(1 / 0.35) + f32(0.5), 0, 1)
        ring = f32(0.5) + f32(0.5) * np.cos(f32(2 * np.pi / RING_PERIOD_MM) * s_mm)
        albedo = albedo * (1 - f32(0.3) * ringed * (1 - ring))[:, None] + (f32(0.12) * ringed * ring)[:, None]
        return albedo, irradiance, cos_inc

    def _auto_exposure(self, irradiance: np.ndarray) -> float:
        """The video processor's gain: the brightest tenth of the wall lands near full scale (every
        endoscope has this, from the trachea to a segmental bronchus)."""
        if len(irradiance) < 16:
            return self.exposure
        top = np.partition(irradiance, int(0.9 * len(irradiance)))[int(0.9 * len(irradiance))]
        return float(np.clip(AGC_TARGET / max(top, 1e-9), 0.2 * self.exposure, 20 * self.exposure))

    def _shade_nodule(self, d, t_exit, reached, o, R, gain, bgr):
        """The nodule where rays reach it through the lumen (down the airway that ends in it): a pale
        bulge. Behind the wall it stays unseen, as in reality."""
        nod = self.airway.nodule
        c = ((nod.center - o) @ R).astype(np.float32)
        if np.linalg.norm(c) - nod.radius > self.depth_mm:
            return
        dc = _ray_dot(d, c)
        disc = dc * dc - (c @ c - nod.radius ** 2)
        t_hit = dc - np.sqrt(np.maximum(disc, 0.0))
        seen = reached & (disc > 0) & (t_hit > 0) & (t_hit < t_exit + 0.5)
        if not seen.any():
            return
        p = d[seen] * t_hit[seen, None]
        cos_inc = np.clip(-np.einsum("ij,ij->i", (p - c) / nod.radius, d[seen]), 0, 1)
        irradiance = cos_inc * d[seen, 2] / np.maximum(t_hit[seen], 1.0) ** 2
        bgr[seen] = _tone(np.float32([0.72, 0.82, 0.92]), gain * irradiance, cos_inc)

    def _shade_forceps(self, d, t_wall, protrusion, jaw_opening, gain, bgr):
        """The forceps out of the working channel, fixed in the camera frame: a Ø 1.8 mm shaft along
        the view axis and two jaws hinged at its end, opened in proportion to the jaw drive's stroke."""
        ox, oy = CHANNEL_OFFSET_MM
        hinge = np.array([ox, oy, protrusion - JAW_LENGTH_MM])
        half = math.radians(JAW_FULL_OPEN_DEG) * min(max(jaw_opening / JAW_STROKE_MM, 0.0), 1.0)
        across = np.array([-oy, ox, 0.0]) / math.hypot(ox, oy)  # the jaws open across the channel's radius
        forward = np.array([0.0, 0.0, 1.0])
        parts = [(np.array([ox, oy, -5.0]), hinge, FORCEPS_RADIUS_MM)]
        parts += [(hinge, hinge + JAW_LENGTH_MM * (math.sin(side * half) * across + math.cos(half) * forward),
                   0.8 * FORCEPS_RADIUS_MM) for side in (1, -1)]
        t_best = np.full(len(d), np.inf, np.float32)
        normal = np.zeros((len(d), 3), np.float32)
        if self.renderer == "c":
            caps = np.float32([[*a, *b, r] for a, b, r in parts])
            self._in_parts(lambda k, a, b: _camkernel.capsules(self._ray_parts[k], caps, t_best[a:b], normal[a:b]))
        else:
            for a, b, r in parts:
                t, n = _capsule_entry(d, a.astype(np.float32), b.astype(np.float32), np.float32(r))
                closer = t < t_best
                t_best[closer], normal[closer] = t[closer], n[closer]
        seen = np.isfinite(t_best) & ((t_best < t_wall) | (t_wall <= 0))
        if not seen.any():
            return
        cos_inc = np.clip(-np.einsum("ij,ij->i", normal[seen], d[seen]), 0, 1)
        # The light guides sit beside the lens, so steel right in front of it is lit from the side,
        # not at 1/t² from a point: cap the irradiance at 3 mm.
        irradiance = cos_inc / np.maximum(t_best[seen], 4.0) ** 2
        steel = np.float32([0.16, 0.17, 0.18])  # dark diffuse, bright highlight: polished metal
        bgr[seen] = _tone(steel, gain * irradiance, cos_inc, shine=0.8, sharpness=8)


def _texture_at(texture: np.ndarray, x: np.ndarray, y: np.ndarray, row: int = 1024) -> np.ndarray:
    """The texture, wrapped and bilinear, at n points (texel coordinates): (n, 3). cv2.remap takes maps
    under 32 767 on a side, so the points go in rows of `row`."""
    n = x.size
    pad = -n % row
    maps = [np.pad(v, (0, pad)).reshape(-1, row) for v in (x, y)]
    return cv2.remap(texture, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).reshape(-1, 3)[:n]


def _pose(position, direction, up) -> tuple[np.ndarray, np.ndarray]:
    """Camera origin and the camera→world rotation whose columns are the image's right, down and
    the view direction (console.nav.lens.camera_frame)."""
    return check_position(position), camera_frame(direction, up)


def _times_rays(vectors: np.ndarray, d: np.ndarray) -> np.ndarray:
    """vectors (m, 3) · rays (3, n) -> (m, n), written out: a product with an inner size of 3 gains
    nothing from BLAS, and OpenBLAS's threads made frames 3x slower now and then on a busy machine."""
    v = vectors.astype(np.float32)
    return v[:, 0:1] * d[0] + v[:, 1:2] * d[1] + v[:, 2:3] * d[2]


def _ray_dot(d: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rows of d (n, 3) · one vector, written out for the same reason."""
    return d[:, 0] * v[0] + d[:, 1] * v[1] + d[:, 2] * v[2]


def _tone(albedo, energy, cos_inc, shine: float = SHINE, sharpness: float = SHARPNESS):
    """Display colour: light on the surface, 1 − e^−E (a soft shoulder instead of clipping), display
    gamma, plus a specular glint where the surface faces the lens (wet mucosa, polished steel)."""
    energy = np.asarray(energy, np.float32)
    lit = cv2.pow(1.0 - cv2.exp(-albedo * energy[:, None]), 1 / 2.2)
    glint = cv2.pow(np.asarray(cos_inc, np.float32), sharpness).reshape(-1) * np.minimum(np.float32(1), 0.5 * energy)
    lit += (np.float32(shine) * glint)[:, None]
    return lit


def _capsule_entry(d: np.ndarray, a: np.ndarray, b: np.ndarray, r: np.float32):
    """First hit of rays from the origin with the capsule a–b of radius r: t (inf if missed) and the
    outward normal there."""
    axis = b - a
    length = float(np.linalg.norm(axis))
    u = axis / length
    du = _ray_dot(d, u)
    A = np.maximum(1 - du * du, 1e-9)
    w0 = -a
    B = _ray_dot(d, w0) - du * (w0 @ u)
    C = w0 @ w0 - (w0 @ u) ** 2 - r * r
    disc = B * B - A * C
    t = np.where(disc > 0, (-B - np.sqrt(np.maximum(disc, 0))) / A, np.inf)
    h = (w0 @ u) + t * du
    t = np.where((h >= 0) & (h <= length) & (t > 0), t, np.inf)
    for centre in (a, b):
        dc = _ray_dot(d, centre)
        disc = dc * dc - (centre @ centre - r * r)
        ts = np.where(disc > 0, dc - np.sqrt(np.maximum(disc, 0)), np.inf)
        t = np.minimum(t, np.where(ts > 0, ts, np.inf))
    p = d * np.where(np.isfinite(t), t, 0)[:, None]
    h = np.clip(_ray_dot(p - a, u), 0, length)
    n = p - (a + h[:, None] * u)
    return t.astype(np.float32), n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)


def _periodic_noise(rng: np.random.Generator, size: int, sigma: float) -> np.ndarray:
    """Gaussian-filtered white noise that tiles (filtered in the frequency domain), unit variance."""
    f = np.fft.fftfreq(size)
    g = np.exp(-2 * (np.pi * sigma) ** 2 * (f[:, None] ** 2 + f[None, :] ** 2))
    n = np.real(np.fft.ifft2(np.fft.fft2(rng.standard_normal((size, size))) * g))
    return (n - n.mean()) / n.std()


def _mucosa_texture(seed: int) -> np.ndarray:
    """Albedo (BGR float32) of the mucosa on a tiling (along, around) grid of TEXEL_MM texels: pink
    base, blotches, a network of fine vessels (zero contours of smooth noise) and fine grain."""
    rng = np.random.default_rng(seed)
    n = TEXTURE_SIZE
    base = np.float32([0.34, 0.40, 0.92])
    blotch = _periodic_noise(rng, n, 30.0)
    patches = lambda sigma: np.clip(_periodic_noise(rng, n, sigma) + 0.3, 0, 1)  # vessels come and go
    vessels = np.exp(-(_periodic_noise(rng, n, 16.0) / 0.05) ** 2) * patches(40.0)
    branches = np.exp(-(_periodic_noise(rng, n, 7.0) / 0.05) ** 2) * patches(25.0)
    capillaries = np.exp(-(_periodic_noise(rng, n, 3.0) / 0.07) ** 2) * patches(12.0)
    grain = _periodic_noise(rng, n, 1.2)
    shade = 1.0 + 0.10 * blotch + 0.05 * grain
    red = 0.7 * vessels + 0.45 * branches + 0.25 * capillaries  # less green and blue, a little darker
    tex = np.empty((n, n, 3), np.float32)
    tex[..., 0] = base[0] * shade * (1 - 0.55 * red)
    tex[..., 1] = base[1] * shade * (1 - 0.6 * red)
    tex[..., 2] = base[2] * shade * (1 - 0.12 * red)
    return tex


# -- sample views, benchmark, command line -----------------------------------------------------

def view_along(airway: Airway, name: str, s_mm: float, back_mm: float = 0.0):
    """A pose on branch `name`'s centerline at arc length s_mm (negative: from its distal end),
    looking along it, with the patient's anterior (or, for an airway heading straight forward or
    back, the head) at the top of the image."""
    b = airway.branch(name)
    s = b.length + s_mm if s_mm < 0 else s_mm
    position = b.point_at(s) - back_mm * b.direction
    d = b.direction
    up = np.array([0.0, 1.0, 0.0]) if abs(d[1]) < 0.9 else np.array([0.0, 0.0, -1.0])
    return position, d, up


def sample_views(airway: Airway) -> dict[str, dict]:
    """Named places for the sample frames: pose and forceps."""
    views = {
        "trachea": view_along(airway, "trachea", 70.0),  # mid-trachea, the main carina ahead
        "carina": view_along(airway, "trachea", -6.0),
        "right-main": view_along(airway, "RMB", 8.0),  # the RUL / bronchus intermedius split ahead
        "segmental": view_along(airway, "RB2", 3.0),
        "forceps": view_along(airway, "BI", 4.0),
    }
    out = {k: {"position": p, "direction": d, "up": u} for k, (p, d, u) in views.items()}
    out["forceps"].update(forceps_protrusion_mm=9.0, jaw_opening_mm=12.0)
    return out


def encode_jpeg(frame: np.ndarray, quality: int = 80) -> bytes:
    ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"cannot JPEG-encode a frame of shape {frame.shape}")
    return buf.tobytes()


def benchmark(airway: Airway | None = None, step_mm: float = 2.0, repeats: int = 2, internal: int = NUMPY_RENDER_SIZE,
              renderer: str = RENDERERS[0], threads: int = RENDER_THREADS, wide: bool = True) -> dict:
    """Per-frame milliseconds (median, p90) at 400×400 from `internal` rays per side, along the route from the upper
    trachea into RB2 (a segmental bronchus), by `renderer` (the compiled one on `threads` threads; OpenCV's own
    threads off): render, render + JPEG encode, and as the baseline the raw cv2 JPEG encode and decode of the same
    frames."""
    cv2.setNumThreads(1)
    airway = airway or Airway.load()
    cam = Camera(airway, internal=internal, renderer=renderer, threads=threads, wide=wide)
    route = airway.route(airway.path("trachea", "RB2"), step=step_mm)
    keep = np.r_[True, np.diff(route.s) > 0]  # junction points repeat
    points = route.points[keep]
    poses = []
    for i in range(5, len(points) - 2):  # from 10 mm down, looking along the route
        d = points[i + 2] - points[i]
        poses.append((points[i], d, np.array([0.0, 1.0, 0.0]) if abs(d[1]) < 0.9 * np.linalg.norm(d) else np.array([0, 0, -1.0])))
    render, both, enc, dec, sizes = [], [], [], [], []
    for _ in range(repeats):
        for p, d, u in poses:
            t0 = time.perf_counter()
            frame = cam.render(p, d, u)
            t1 = time.perf_counter()
            jpeg = encode_jpeg(frame)
            t2 = time.perf_counter()
            encode_jpeg(frame)
            t3 = time.perf_counter()
            cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
            t4 = time.perf_counter()
            render.append(t1 - t0), both.append(t2 - t0), enc.append(t3 - t2), dec.append(t4 - t3)
            sizes.append(len(jpeg))
    stats = lambda x: {"median_ms": round(float(np.median(x)) * 1e3, 2), "p90_ms": round(float(np.percentile(x, 90)) * 1e3, 2)}
    return {"frames": len(render), "size": [cam.width, cam.height], "internal": cam.internal, "renderer": renderer, "threads": cam.threads,
            "wide": cam.wide,
            "render": stats(render), "render_and_encode": stats(both),
            "baseline_jpeg_encode": stats(enc), "baseline_jpeg_decode": stats(dec),
            "jpeg_kb_median": round(float(np.median(sizes)) / 1024, 1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m backend_sim.camera", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, help="write the sample frames (PNG) into this folder")
    ap.add_argument("--bench", action="store_true", help="print per-frame timings (JSON)")
    args = ap.parse_args(argv)
    if not (args.out or args.bench):
        ap.error("nothing to do: give --out DIR and/or --bench")
    airway = Airway.load()
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        cam = Camera(airway, internal=default_render_size(400, 400))  # as the simulator sends them
        for name, view in sample_views(airway).items():
            cv2.imwrite(str(args.out / f"camera-{name}.png"), cam.render(**view))
            print(args.out / f"camera-{name}.png")
    if args.bench:
        print(json.dumps(benchmark(airway), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
