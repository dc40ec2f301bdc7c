"""The bending section's live shape: the Cosserat rod (backend_sim.rod) solved for the drive's bend and
the contact force, placed in the robot frame by the axial advance and rotation (the seed's kinematics).

Rod frame: clamp at the section's base, axis +z, the drive bending toward +y. The rotation α turns it
about z so that at α = 0 the bend goes toward +y and in general toward (sin α, cos α, 0), as in T05.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from backend_sim.config import RodConfig
from backend_sim.rod import Loads, RodParams, RodState, solve


def _rz(alpha: float) -> np.ndarray:
    """Rod frame → robot frame for rotation α (rad): maps +y to (sin α, cos α, 0)."""
    c, s = math.cos(alpha), math.sin(alpha)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class TipSample:
    position: np.ndarray  # mm, robot frame
    direction: np.ndarray  # unit tangent, robot frame
    up: np.ndarray  # unit, ⟂ direction: the bend's side of the tip (the camera's image top)
    bend_deg: float
    contact_force: np.ndarray  # N, robot frame
    force: float  # N
    deflection: float  # mm, the contact's share of the tip displacement
    solve_ms: float
    shape: np.ndarray  # (n, 3) centerline base → tip, mm, robot frame


class TipModel:
    def __init__(self, cfg: RodConfig):
        self.cfg = cfg
        self.params = RodParams(length=cfg.length, diameter=cfg.diameter, youngs_modulus=cfg.youngs_modulus,
                                density=cfg.density, shear_coefficient=cfg.shear_coefficient, steps=cfg.steps)
        self._warm: dict[str, RodState] = {}
        self._cache: tuple | None = None  # (inputs, free tip, loaded tip, direction) of the last solve

    def _solve(self, kind: str, loads: Loads):
        st = solve(self.params, loads, guess=self._warm.get(kind))
        self._warm[kind] = st
        return st

    def sample(self, axial: float, rotation_deg: float, bend_deg: float,
               contact_force=(0.0, 0.0, 0.0), contact_at: float = -1.0) -> TipSample:
        t0 = time.perf_counter()
        alpha, beta = math.radians(rotation_deg), math.radians(bend_deg)
        F = np.asarray(contact_force, dtype=float)
        inputs = (round(rotation_deg, 4), round(bend_deg, 4), tuple(np.round(F, 6)), contact_at)
        if self._cache is None or self._cache[0] != inputs:  # re-solve only when the shape can change
            Rz = _rz(alpha)
            gravity = Rz.T @ np.asarray(self.cfg.gravity, dtype=float)
            free = self._solve("free", Loads(gravity=gravity, bend=beta))
            loaded = free
            if np.any(F):
                at = self.params.length if contact_at < 0 else min(contact_at, self.params.length)
                loaded = self._solve("loaded", Loads(gravity=gravity, bend=beta, point_forces=[(at, Rz.T @ F)]))
            # (the free tip turned as the loaded shape is, by the same product: no contact is exactly no deflection)
            self._cache = (inputs, (free.p @ Rz.T)[-1], loaded.p @ Rz.T, Rz @ loaded.tip_frame[:, 2],
                           Rz @ loaded.tip_frame[:, 1])
        _, free_tip, shape, direction, up = self._cache
        base = np.array([0.0, 0.0, axial])
        return TipSample(position=shape[-1] + base, direction=direction, up=up, bend_deg=bend_deg, contact_force=F,
                         force=float(np.linalg.norm(F)), deflection=float(np.linalg.norm(shape[-1] - free_tip)),
                         solve_ms=(time.perf_counter() - t0) * 1e3, shape=shape + base)
