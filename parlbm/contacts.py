"""Contact model set-up: material pair tables, damping from restitution, walls, obstacles, cells.

Normal force (Hertz with Tsuji et al. 1992 damping):
    F_n = k delta^(3/2) + alpha sqrt(m* k) delta^(1/4) d(delta)/dt,   k = 4/3 E* sqrt(R*),
clipped at F_n >= 0 (no attraction at the end of a contact). In the variables
x = delta/delta_0, tau = t v/delta_0 this impact is x'' = -x^(3/2) - alpha x^(1/4) x' for
every m*, R*, E* and impact speed v, so the restitution e depends on alpha only: e(v) is
constant over impact speed (unlike a linear dashpot on a Hertz spring, where 1 - e grows as
v^(1/5)). alpha(e) is found once per restitution value by bisection on that dimensionless
impact, integrated with RK4 (`kernels.dem.hertz_restitution`, 1e-9 accurate). e = 1 gives
alpha = 0 (elastic).
Tangential (Mindlin): spring k_t = 8 G* sqrt(R* delta), elongation kept per contact,
Coulomb limit mu F_n; no tangential dashpot (energy goes by sliding and normal damping).
Pair values: 1/E* = (1 - nu1^2)/E1 + (1 - nu2^2)/E2, 1/G* = (2 - nu1)/G1 + (2 - nu2)/G2
(G = E / (2 (1 + nu))); friction and restitution of a pair are the means of the two
materials' values. Walls and obstacles are rigid bodies of the scene's wall material
(boundary.material), of infinite mass; R* = r for planes, boxes and cylinders, r R/(r + R)
for a spherical obstacle. A velocity face is a wall moving in its plane (its tangential
velocity enters the contact's relative velocity); pressure and outflow faces are open: a
particle whose centre crosses one is removed.
Elastic Hertz impact at normal speed v: contact time t_c = 2.868 (m*^2 / (R* E*^2 v))^(1/5),
peak overlap delta_max = (5 m* v^2 / (4 k))^(2/5), peak force k delta_max^(3/2).
Nothing here is collective.
"""
from __future__ import annotations

import functools
import math

import numpy as np

from parlbm.kernels.dem import hertz_restitution

WALL_FACES = ("x_min", "x_max", "y_min", "y_max", "z_min", "z_max")
WALL_TYPES = ("no_slip", "free_slip", "velocity")  # faces that are walls for the particles
OPEN_TYPES = ("pressure", "outflow")              # faces that remove the particles crossing them
OBSTACLE_TYPES = {"box": 0, "sphere": 1, "cylinder": 2}


@functools.lru_cache(maxsize=None)
def damping_alpha(e):
    """Tsuji damping coefficient alpha giving restitution e (0 < e <= 1)."""
    if e >= 1.0:
        return 0.0
    lo, hi = 0.0, 1.0
    while hertz_restitution(hi, 4000)[0] > e:
        hi *= 2.0
        if hi > 1e4:
            raise ValueError(f"restitution {e} is too small for the Hertz-Tsuji damping")
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if hertz_restitution(mid, 4000)[0] > e:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def hertz_time(mstar, rstar, estar, v):
    """Elastic Hertz contact duration t_c = 2.868 (m*^2 / (R* E*^2 v))^(1/5)."""
    return 2.868 * (mstar ** 2 / (rstar * estar ** 2 * v)) ** 0.2


def hertz_peak(mstar, rstar, estar, v):
    """(peak force, peak overlap) of an elastic Hertz impact at normal speed v."""
    k = 4.0 / 3.0 * estar * math.sqrt(rstar)
    dmax = (1.25 * mstar * v * v / k) ** 0.4  # 1/2 m* v^2 = 2/5 k delta^(5/2)
    return k * dmax ** 1.5, dmax


class MaterialTable:
    """Pair tables (n+1) x (n+1) over the scene's materials; index n is the wall material.

    Arrays estar, gstar, mu, alpha, e. ``wall`` is the wall row index (n).
    """

    def __init__(self, materials, wall_material=None):
        mats = list(materials)
        names = [m.name for m in mats]
        wm = mats[names.index(wall_material)] if wall_material in names else mats[0]
        mats.append(wm)
        k = len(mats)
        self.wall = k - 1
        self.estar, self.gstar = np.zeros((k, k)), np.zeros((k, k))
        self.mu, self.alpha, self.e = np.zeros((k, k)), np.zeros((k, k)), np.zeros((k, k))
        for a, A in enumerate(mats):
            for b, B in enumerate(mats):
                self.estar[a, b] = 1.0 / ((1 - A.poisson_ratio ** 2) / A.young_modulus
                                          + (1 - B.poisson_ratio ** 2) / B.young_modulus)
                ga = A.young_modulus / (2 * (1 + A.poisson_ratio))
                gb = B.young_modulus / (2 * (1 + B.poisson_ratio))
                self.gstar[a, b] = 1.0 / ((2 - A.poisson_ratio) / ga + (2 - B.poisson_ratio) / gb)
                self.mu[a, b] = 0.5 * (A.friction + B.friction)
                self.e[a, b] = 0.5 * (A.restitution + B.restitution)
                self.alpha[a, b] = damping_alpha(float(self.e[a, b]))
        self.density = np.array([m.density for m in mats[:-1]])


def walls(scene, lengths):
    """Planes of the domain faces that are walls for particles: (points (k, 3), inward normals
    (k, 3), wall velocities (k, 3)). no_slip and free_slip faces are fixed walls; a velocity face
    is a wall that moves in its plane with the tangential part of the face's velocity (the
    scene's moving lid; an inflow face holds the grains back like a screen)."""
    pts, nrm, vel = [], [], []
    for f, name in enumerate(WALL_FACES):
        a, hi = f // 2, f % 2
        face = scene.boundary[name]
        if scene.domain.periodic[a] or face.type not in WALL_TYPES:
            continue
        p, n, u = np.zeros(3), np.zeros(3), np.zeros(3)
        p[a] = lengths[a] if hi else 0.0
        n[a] = -1.0 if hi else 1.0
        if face.type == "velocity":
            u[:] = face.value
            u[a] = 0.0
        pts.append(p)
        nrm.append(n)
        vel.append(u)
    return np.array(pts).reshape(-1, 3), np.array(nrm).reshape(-1, 3), np.array(vel).reshape(-1, 3)


def open_faces(scene):
    """Open faces (pressure, outflow) as an array (k, 2) of (axis, side: 0 low, 1 high): a
    particle whose centre of mass crosses one leaves the domain and is removed."""
    out = [(f // 2, f % 2) for f, name in enumerate(WALL_FACES)
           if not scene.domain.periodic[f // 2] and scene.boundary[name].type in OPEN_TYPES]
    return np.array(out, dtype=np.int64).reshape(-1, 2)


def obstacles(scene):
    """Scene obstacles as (types (k,) int64, parameters (k, 8)) for the contact kernel."""
    typ, par = [], []
    for o in scene.obstacles:
        r = o.region
        p = np.zeros(8)
        if r.shape == "box":
            p[:3], p[3:6] = r.min, r.max
        elif r.shape == "sphere":
            p[:3], p[3] = r.center, r.radius
        elif r.shape == "cylinder":
            p[:3], p[3], p[4], p[5] = r.base, "xyz".index(r.axis), r.radius, r.height
        else:
            raise ValueError(f"obstacle {o.name}: shape {r.shape!r} is not supported for particles")
        typ.append(OBSTACLE_TYPES[r.shape])
        par.append(p)
    return np.array(typ, dtype=np.int64), np.array(par).reshape(-1, 8)


class CellGrid:
    """Linked-cell buffers over a box; reused between steps (grown when needed)."""

    def __init__(self):
        self.cell_start = np.zeros(1, np.int64)
        self.cell_of = np.zeros(0, np.int64)
        self.items = np.zeros(0, np.int64)

    def setup(self, cx, nc, h):
        """Box and cell size for the nc component positions cx (cell size >= h, at most ~2
        cells per component). Returns (lo, h, dims)."""
        if nc == 0:
            lo, hi = np.zeros(3), np.ones(3) * h
        else:
            lo, hi = cx[:nc].min(axis=0), cx[:nc].max(axis=0)
            if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
                # NaN cell indices would end in an integer division by zero (SIGFPE) in the kernels
                from parlbm.errors import InstabilityError

                raise InstabilityError("DEM: a particle position is not finite (NaN or inf): the contact "
                                       "forces blew up; lower the DEM time step or soften the material")
        ext = np.maximum(hi - lo, h)
        while np.prod(np.floor(ext / h) + 1) > 2 * nc + 64:
            h *= 1.26
        dims = (np.floor(ext / h) + 1).astype(np.int64)
        ncell = int(np.prod(dims))
        if len(self.cell_start) < ncell + 1:
            self.cell_start = np.zeros(max(ncell + 1, 2 * len(self.cell_start)), np.int64)
        if len(self.items) < nc:
            self.items = np.zeros(max(nc, 2 * len(self.items)), np.int64)
            self.cell_of = np.zeros(len(self.items), np.int64)
        return lo, float(h), dims
