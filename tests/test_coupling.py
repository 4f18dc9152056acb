"""Fluid-particle coupling (parlbm.coupling, parlbm.kernels.coupling), serial, lattice units.

Each case builds a Fluid on a periodic box (a bare boundary table: no walls) and steps it in
the coupled order of parlbm.coupling: stream-collide, swap, map (rebuild when the flags
changed), prepare, fill, forces. References: REFERENCES.md (Hasimoto / Sangani & Acrivos drag
on a simple cubic array, K(c); Stokes settling in a periodic box, U = U_St / K(c)).

Measured with the default fluid (TRT, Lambda = 3/16, tau = 1), sphere centred on a lattice
node (drag) or off it (settling):
- drag on a fixed sphere, c = 0.0654, body force on the fluid (K / (1 - c) against the series,
  test_drag_simple_cubic_array): +3.7% (d = 8, L = 16), +2.1% (d = 12, L = 24); independent of
  tau with Lambda = 3/16. Four fractions at d = 16 against Zick & Homsy: within 3%
  (test_drag_simple_cubic_array_four_fractions).
- settling at Re 0.05-0.07: U from U_St / K(c) -0.3% (d = 8, L = 32), -0.8% (d = 8, L = 48),
  -0.7% (d = 12, L = 48), -1.2% (d = 12, L = 72); the test runs the first.
- rank invariance (a 1- and 2-rank script, not a test here): a sphere moving across the
  block cut gives bit-identical fluid fields and link mass book on 1 and 2 ranks.
"""
import math
from types import SimpleNamespace

import numpy as np
import pytest
from mpi4py import MPI

from decomposition.cartesian import ProcessGrid, Subdomain
from parlbm.coupling import LUB_H_C, Coupling
from parlbm.flags import FLUID, PARTICLE
from parlbm.fluid import Fluid
from parlbm.kernels import coupling as kc
from parlbm.particles import ShapeTable, quat_matrix, random_quaternions, tetrahedron_components

ROT0 = np.array([[1.0, 0.0, 0.0, 0.0]])


def bare_table():
    """A boundary table with no walls, obstacles or open faces (all faces periodic)."""
    n = 7
    return SimpleNamespace(kind=np.zeros(n, np.int64), u=np.zeros((n, 3)), rho=np.ones(n),
                           face_axis=np.array([-1, 0, 0, 1, 1, 2, 2]),
                           face_inward=np.array([0, 1, -1, 1, -1, 1, -1]), names=[""] * n)


def periodic_fluid(n, tau=1.0, g=(0.0, 0.0, 0.0)):
    grid = ProcessGrid(MPI.COMM_SELF, (n, n, n), (True, True, True))
    sub = Subdomain(grid)
    flag = np.full(sub.ghosted_shape, FLUID, dtype=np.uint8, order="F")
    bid = np.zeros(sub.ghosted_shape, dtype=np.int16, order="F")
    return Fluid(sub, flag, bid, bare_table(), tau, "trt", g)


def start(fl, cp, state, u=(0.0, 0.0, 0.0)):
    """Map the particles, build the runs, initialise the fluid at rest (or at u), fill."""
    cp.map(*state)
    fl.rebuild()
    fl.initialise(u=u)
    cp.fill()


def step(fl, cp, state):
    """One coupled step in the order of parlbm.coupling; returns (force, torque)."""
    fl.collide_runs()
    fl.swap()
    if cp.map(*state):
        fl.rebuild()
    fl.prepare()
    cp.fill()
    return cp.forces()


def sphere(x, r, v=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0)):
    return (np.array([x], float), ROT0, np.array([v], float), np.array([w], float), np.array([0]), np.array([r], float))


def k_series(c):
    """Hasimoto / Sangani & Acrivos: K(c) of a simple cubic array (REFERENCES.md)."""
    return 1.0 / (1 - 1.7601 * c ** (1 / 3) + c - 1.5593 * c ** 2 + 3.9799 * c ** (8 / 3) - 3.0734 * c ** (10 / 3))


def brute_mask(fl, centres, radii):
    """Ghosted cells whose centre is inside one of the spheres (with periodic images)."""
    n = fl.sub.grid.global_shape
    idx = [np.arange(s) - 1 + int(o) + 0.5 for s, o in zip(fl.shape, fl.sub.start)]
    X, Y, Z = np.meshgrid(*idx, indexing="ij")
    m = np.zeros(fl.shape, dtype=bool)
    for c, r in zip(centres, radii):
        for s in np.ndindex(3, 3, 3):
            sh = (np.array(s) - 1) * np.array(n)
            m |= (X - c[0] - sh[0]) ** 2 + (Y - c[1] - sh[1]) ** 2 + (Z - c[2] - sh[2]) ** 2 < r * r
    return m


# ---------------------------------------------------------------------------- mapping

def test_sphere_cell_count():
    fl = periodic_fluid(24)
    cp = Coupling(fl, ShapeTable())
    rng = np.random.default_rng(1)
    r = 6.0
    counts = []
    for _ in range(8):
        x = 12.0 + rng.uniform(-0.5, 0.5, 3)
        cp.map(*sphere(x, r))
        mask = brute_mask(fl, [x], [r])
        assert np.array_equal(fl.flag == PARTICLE, mask)
        assert np.array_equal(cp.pid.reshape(fl.shape, order="F") == 0, mask)
        counts.append(cp.particle_cells())
    vol = 4 / 3 * math.pi * r ** 3
    err = np.array(counts) / vol - 1
    assert np.abs(err).max() < 0.03, err   # measured: within 2.4%
    assert abs(err.mean()) < 0.01, err      # measured: 0.3%


def test_clump_cells():
    shapes = ShapeTable()
    t = shapes.add(("tetrahedron",), tetrahedron_components())
    fl = periodic_fluid(24)
    cp = Coupling(fl, shapes)
    q = random_quaternions(np.random.default_rng(3), 1)
    R, X = 6.0, np.array([[12.2, 11.9, 12.4]])
    cp.map(X, q, np.zeros((1, 3)), np.zeros((1, 3)), np.array([t]), np.array([R]))
    s = shapes.first[t]
    off = shapes.off[s:s + 4] * R
    centres = X[0] + off @ quat_matrix(q[0]).T
    mask = brute_mask(fl, centres, shapes.rad[s:s + 4] * R)
    assert np.array_equal(fl.flag == PARTICLE, mask)
    assert abs(cp.particle_cells() / (4 / 3 * math.pi * R ** 3) - 1) < 0.03  # volume-equivalent radius


def test_periodic_image_and_ghosts():
    fl = periodic_fluid(24)
    cp = Coupling(fl, ShapeTable())
    cp.map(*sphere((12.0, 12.3, 11.6), 5.0))
    inside = cp.particle_cells()
    cp.map(*sphere((0.0, 0.3, 11.6), 5.0))   # the same sphere shifted by whole cells, across the x and y faces
    assert cp.n_unc > 0 and cp.n_cov > 0
    assert cp.particle_cells() == inside
    f = fl.flag
    assert np.array_equal(f[0], f[-2]) and np.array_equal(f[-1], f[1])   # ghosts: the periodic images
    assert np.array_equal(f[:, 0], f[:, -2]) and np.array_equal(f[:, -1], f[:, 1])
    assert np.array_equal(brute_mask(fl, [(0.0, 0.3, 11.6)], [5.0]), f == PARTICLE)


def test_block_edge_two_blocks():
    """map_cells on the two ghosted blocks of a 2 x 1 x 1 split marks the one-block cells,
    ghosts included (each block sees the sphere that straddles the cut)."""
    n = (24, 16, 16)
    x, r = np.array([[11.7, 8.2, 7.9]]), np.array([5.5])

    def mapped(rank, size):
        grid = ProcessGrid.geometry(size, rank, n, (False, True, True), (size, 1, 1))
        sub = Subdomain(grid)
        shape = np.array(sub.ghosted_shape)
        G = int(np.prod(shape))
        flag = np.full(G, FLUID, np.uint8)
        pid = np.full(G, -1, np.int32)
        buf = [np.zeros(4000, np.int64) for _ in range(7)]
        # periodic y and z images are not needed here: the sphere stays inside along them
        kc.map_cells(x, r, np.array([0]), np.zeros((1, 3)), (sub.start - 1).astype(float), shape, flag, pid,
                     np.zeros(G, np.int32), 1, buf[0], 0, buf[1], buf[2], np.zeros((4000, 3)), np.zeros(G, np.int32),
                     *buf[3:], False, np.zeros(4000, np.uint8), np.zeros(4000, np.int64))
        return sub, flag.reshape(tuple(shape), order="F")

    one, f1 = mapped(0, 1)
    for rank in (0, 1):
        sub, f = mapped(rank, 2)
        i0 = int(sub.start[0])
        assert np.array_equal(f, f1[i0:i0 + f.shape[0]])
    assert 0 < np.count_nonzero(f1 == PARTICLE)


# ---------------------------------------------------------------------------- forces

def test_fixed_sphere_at_rest_no_force():
    fl = periodic_fluid(20)
    cp = Coupling(fl, ShapeTable())
    st = sphere((10.2, 9.7, 10.4), 4.0)
    start(fl, cp, st)
    for _ in range(20):
        F, T = step(fl, cp, st)
    assert np.abs(F).max() < 1e-13 and np.abs(T).max() < 1e-13


def moving_sphere(d, L, U, fluid_u, steps, **opts):
    """A sphere moved at the constant velocity U through a periodic box; returns the forces
    of each step, the Stokes drag scale 6 pi mu a |U| and the largest relative deviation of
    fluid mass from (initial mass + the coupling's book)."""
    fl = periodic_fluid(L)
    cp = Coupling(fl, ShapeTable(), **opts)
    X = np.array([L / 2 + 0.13, L / 2 - 0.31, L / 2 + 0.07])
    U = np.asarray(U, float)
    start(fl, cp, sphere(X, d / 2, U), u=fluid_u)
    m0 = cp.fluid_mass() - cp.book()
    n0 = cp.particle_cells()
    forces, dev, changed = [], 0.0, 0
    for _ in range(steps):
        X = X + U
        F, _ = step(fl, cp, sphere(X, d / 2, U))
        changed += cp.n_cov + cp.n_unc
        forces.append(F[0].copy())
        dev = max(dev, abs(cp.fluid_mass() - cp.book() - m0) / m0)
    assert changed > 100  # the sphere crossed cells
    return np.array(forces), 6 * math.pi / 6 * d / 2 * np.linalg.norm(U), dev, cp.particle_cells() - n0


def test_galilean_invariance():
    """A sphere moving with the fluid: the link momentum exchange is zero to round-off at every
    step (the moving bounce-back returns the co-moving equilibrium exactly); with the covered
    and uncovered cells' momentum (impulse) the force fluctuates when the sphere's cell count
    changes: their sum over the steps is the momentum rho U of the cells gained."""
    U = (0.03, 0.02, 0.01)
    F, scale, _, _ = moving_sphere(8, 24, U, U, 120, impulse=False)
    assert np.abs(F).max() < 1e-11 * scale   # measured 1.2e-13
    F, scale, _, dn = moving_sphere(8, 24, U, U, 120)
    assert np.abs(F.sum(axis=0) - dn * np.array(U)).max() < 1e-11 * scale
    assert np.abs(F).max() < 0.5 * scale     # measured 0.32: one cell's momentum in a step


@pytest.mark.parametrize("refill", ["equilibrium", "neq"])
def test_mass_book_moving_sphere(refill):
    """A sphere moved through a closed periodic box at rest: fluid mass = initial mass + book
    (covered, uncovered cells and the moving links) to round-off at every step."""
    F, scale, dev, _ = moving_sphere(8, 20, (0.04, -0.03, 0.02), (0.0, 0.0, 0.0), 100, refill=refill)
    assert dev < 1e-13   # measured 1.0e-14
    assert np.all(np.isfinite(F))


def drag_K(d, L, tau=1.0, g=2e-6):
    """K of a fixed sphere (centred on a lattice node) in a periodic box driven by the body
    force g along x, to steady state: F / (6 pi mu a U), U the superficial velocity."""
    fl = periodic_fluid(L, tau, (g, 0.0, 0.0))
    cp = Coupling(fl, ShapeTable())
    start(fl, cp, sphere((L / 2,) * 3, d / 2))
    last = None
    for n in range(1, 40001):
        fl.step()
        cp.fill()
        if n % 200 == 0:
            F, _ = cp.forces()
            if last is not None and abs(F[0, 0] - last) < 1e-6 * abs(F[0, 0]):
                break
            last = F[0, 0]
    rho, u = fl.moments()
    body = g * rho.sum()
    U = u[..., 0].sum() / L ** 3
    nu = (tau - 0.5) / 3
    return F[0], body, F[0, 0] / (6 * math.pi * nu * d / 2 * U)


@pytest.mark.parametrize("d, L, measured", [(8, 16, 0.0374), (12, 24, 0.0213)])
def test_drag_simple_cubic_array(d, L, measured):
    """The body force acts on the fluid only, so the sphere takes f V_fluid; driven by a mean
    pressure gradient f (Zick & Homsy, Sangani & Acrivos) it would take f L^3, the fluid's
    flow being the same: K of the references is the measured one over (1 - c)."""
    F, body, K = drag_K(d, L)
    assert abs(F[0] / body - 1) < 1e-5     # momentum balance: the links take the whole body force
    assert abs(F[1]) < 1e-12 * body and abs(F[2]) < 1e-12 * body
    c = math.pi / 6 * d ** 3 / L ** 3
    err = K / (1 - c) / k_series(c) - 1
    assert abs(err) < 0.05
    assert abs(err - measured) < 0.003, err


# Zick & Homsy (1982), J. Fluid Mech. 115, 13, Table 2: K of a simple cubic array (REFERENCES.md)
ZICK_HOMSY = {0.027: 2.008, 0.064: 2.810, 0.125: 4.292, 0.216: 7.442, 0.343: 15.4}


@pytest.mark.parametrize("c, L, measured", [pytest.param(0.027, 43, 0.0017, marks=pytest.mark.slow),
                                            (0.064, 31, 0.0255), (0.125, 25, 0.0085), (0.216, 21, 0.0293)])
def test_drag_simple_cubic_array_four_fractions(c, L, measured):
    """Drag on a simple cubic array at four volume fractions, spheres of about 16 cells
    (d = L (6 c / pi)^(1/3): 16.0, 15.4, 15.5, 15.6) centred on a cell, TRT tau = 1: K / (1 - c)
    (test_drag_simple_cubic_array) against Zick & Homsy within 5% (measured +0.2%, +2.6%, +0.9%,
    +2.9%; +5.0% at c = 0.343, L = 19). The staircase matters: the same fractions with the centre
    on a cell corner (L even: 32, 26, 22) give +4.7%, +5.4%, +3.3%. c = 0.027 (43^3 cells, 76 s)
    runs in `make test-slow`."""
    d = L * (6 * c / math.pi) ** (1 / 3)
    F, body, K = drag_K(d, L)
    assert abs(F[0] / body - 1) < 1e-5
    err = K / (1 - c) / ZICK_HOMSY[c] - 1
    assert abs(err) < 0.05, err
    assert abs(err - measured) < 0.003, err


def settling_error(d, L, rho_s=2.0, force=0.019, steps=3000, window=500):
    """A free sphere settling under the net force `force` (gravity less buoyancy, applied to
    the sphere) in a periodic box whose fluid carries the opposite force (the back flow keeps
    the total momentum zero), one explicit sphere update per LBM step. Returns the relative
    error of the settling speed (relative to the fluid, superficial, as the drag's U) against
    U_St / K(c), averaged over the last `window` steps, and the Reynolds number."""
    a = d / 2
    V = 4 / 3 * math.pi * a ** 3
    m, inertia = rho_s * V, 0.4 * rho_s * V * a * a
    fl = periodic_fluid(L)
    cp = Coupling(fl, ShapeTable())
    x = np.array([L / 2 + 0.1, L / 2 - 0.2, L / 2 + 0.3])
    v, w = np.zeros(3), np.zeros(3)
    start(fl, cp, sphere(x, a))
    fext = np.array([0.0, 0.0, -force])
    samples = []
    for n in range(steps):
        fl.g = tuple(-fext / fl.fluid_cells)
        F, T = step(fl, cp, sphere(x, a, v, w))
        v = v + (F[0] + fext) / m
        w = w + T[0] / inertia
        x = x + v
        if n >= steps - window and n % 25 == 0:
            _, u = fl.moments()
            samples.append(-((1 - V / L ** 3) * v[2] - u[..., 2].sum() / L ** 3))
    nu = 1 / 6
    ref = force / (6 * math.pi * nu * a) / k_series(V / L ** 3)
    U = float(np.mean(samples))
    return U / ref - 1, U * d / nu


def test_settling_sphere_periodic_box():
    err, re = settling_error(8, 32)
    assert re < 0.1
    assert abs(err) < 0.01, err   # measured -0.3%


@pytest.mark.slow
@pytest.mark.parametrize("L, measured", [(48, -0.007), (72, -0.0175)])
def test_settling_sphere_d12_two_boxes(L, measured):
    """d = 12 in two periodic boxes (48^3 and 72^3 cells): U_St / K(c) within 5% (measured
    -0.7% and -1.7% after 3000 steps; the larger box's flow is still developing, its viscous
    time L^2 / nu being 31,000 steps). About 40 s for both on 2 threads: `make test-slow`."""
    err, re = settling_error(12, L)
    assert re < 0.1
    assert abs(err) < 0.05 and abs(err - measured) < 0.004, err


# ---------------------------------------------------------------------------- lubrication

def test_lubrication_pair_and_wall():
    mu = 1 / 6
    r1, r2, h = 4.0, 3.0, 0.2
    x = np.array([[10.0, 10.0, 10.0], [10.0 + r1 + r2 + h, 10.0, 10.0]])
    v = np.array([[0.01, 0.0, 0.0], [-0.005, 0.002, 0.0]])
    force, torque = np.zeros((2, 3)), np.zeros((2, 3))
    kc.lubrication_pairs(x, np.array([r1, r2]), np.array([0, 1]), v, x, np.zeros(3), mu, LUB_H_C, 0.01, force, torque,
                         np.ones(2), 0.0)
    rr = r1 * r2 / (r1 + r2)
    expect = -6 * math.pi * mu * rr ** 2 * (1 / h - 1 / LUB_H_C) * 0.015
    assert np.allclose(force[0], [expect, 0, 0], rtol=1e-12, atol=0) and np.allclose(force[1], -force[0])
    assert np.abs(torque).max() < 1e-15
    # beyond the threshold: nothing; in contact: the cut-off gap
    far = x.copy()
    far[1, 0] += LUB_H_C
    f2 = np.zeros((2, 3))
    kc.lubrication_pairs(far, np.array([r1, r2]), np.array([0, 1]), v, far, np.zeros(3), mu, LUB_H_C, 0.01, f2,
                         np.zeros((2, 3)), np.ones(2), 0.0)
    assert not f2.any()
    # wall z = 2 below a sphere at gap 0.1 moving down
    xs = np.array([[5.0, 5.0, 2.0 + r1 + 0.1]])
    fw, tw = np.zeros((1, 3)), np.zeros((1, 3))
    kc.lubrication_walls(xs, np.array([r1]), np.array([0]), np.array([[0.0, 0.0, -0.01]]), xs, np.zeros(3),
                         np.array([[0.0, 0.0, 1.0]]), np.array([2.0]), mu, LUB_H_C, 0.01, fw, tw,
                         np.ones(1), 0.0)
    assert np.isclose(fw[0, 2], 6 * math.pi * mu * r1 ** 2 * (1 / 0.1 - 1 / LUB_H_C) * 0.01, rtol=1e-12)
    assert fw[0, 0] == 0 and fw[0, 1] == 0


def test_lubrication_coupling_clump_parents():
    """Coupling.lubrication on the components of the last map: a pair of spheres closing in,
    forces equal and opposite, none for a particle with itself."""
    fl = periodic_fluid(24)
    cp = Coupling(fl, ShapeTable())
    x = np.array([[8.0, 12.0, 12.0], [16.3, 12.0, 12.0]])
    v = np.array([[0.01, 0.0, 0.0], [0.0, 0.0, 0.0]])
    cp.map(x, np.repeat(ROT0, 2, axis=0), v, np.zeros((2, 3)), np.array([0, 0]), np.array([4.0, 4.0]))
    f, t = cp.lubrication(1 / 6)
    assert f[0, 0] < 0 and np.allclose(f[1], -f[0]) and np.abs(t).max() < 1e-15


def test_rows_renumbered_by_id_and_unwrapped_positions():
    """Two spheres whose rows swap between maps (as after a DEM migration) and whose positions
    are given as far periodic images: the same cells, and uncovered cells refilled with the
    velocity of the particle that left them, found by id."""
    fl = periodic_fluid(24)
    cp = Coupling(fl, ShapeTable())
    x = np.array([[6.0, 6.0, 6.0], [17.0, 17.0, 17.0]])
    v = np.array([[0.05, 0.0, 0.0], [0.0, -0.04, 0.0]])
    rot, sh, r = np.repeat(ROT0, 2, axis=0), np.array([0, 0]), np.array([3.5, 3.5])
    cp.map(x, rot, v, np.zeros((2, 3)), sh, r, np.array([10, 20]))
    fl.rebuild()
    fl.initialise()
    x2 = (x + 10 * v)[::-1] + np.array([[24.0, -48.0, 0.0], [-24.0, 0.0, 72.0]])
    cp.map(x2, rot, v[::-1], np.zeros((2, 3)), sh, r, np.array([20, 10]))
    assert np.array_equal(fl.flag == PARTICLE, brute_mask(fl, (x + 10 * v) % 24, r))
    assert cp.n_unc > 0
    f = fl.copy(fl.parity)
    for x_unc, p in zip(cp._unc[:cp.n_unc], cp._unc_p[:cp.n_unc]):
        i, j, k = np.unravel_index(x_unc, fl.shape, order="F")
        if min(i, j, k) < 1 or max(i, j, k) > 24:
            continue
        cells = f[:, i, j, k]
        u = (cells[:, None] * np.array(__import__("parlbm.lattice").lattice.C)).sum(0) / cells.sum()
        assert np.allclose(u, v[::-1][p], atol=1e-12)


def test_links_grouped_by_fluid_cell_and_particle():
    """add_links gives every link (an interior liquid cell x, a direction q with x - c_q a
    particle cell) once, grouped by (x, particle) with q ascending and the group's first link
    marked (fill_and_force rounds a group's sums once): against a brute-force enumeration, for
    two spheres 1.4 cells apart (fluid cells between them see both) and one across the
    periodic seam."""
    from parlbm.lattice import C

    fl = periodic_fluid(24)
    cp = Coupling(fl, ShapeTable())
    X = np.array([[8.3, 12.1, 11.7], [16.7, 12.4, 11.9], [1.2, 3.5, 20.0]])
    n = len(X)
    cp.map(X, np.tile(ROT0, (n, 1)), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n, np.int64),
           np.array([3.5, 3.5, 4.0]))
    m = cp.n_links
    lx, lq = cp.link_x[:m], cp.link_q[:m].astype(np.int64)
    q = lq & kc.QMASK
    flag, pid = cp.flag_flat, cp.pid
    nx, ny, nz = (int(v) for v in cp.dims)
    expect = set()
    for z in range(1, nz - 1):
        for y in range(1, ny - 1):
            for xi in range(1, nx - 1):
                x = xi + nx * (y + ny * z)
                if flag[x] != FLUID:
                    continue
                for k in range(1, 19):
                    yc = x - (C[k][0] + C[k][1] * nx + C[k][2] * nx * ny)
                    if flag[yc] == PARTICLE:
                        expect.add((x, k, yc))
    off = np.array([C[k][0] + C[k][1] * nx + C[k][2] * nx * ny for k in range(19)])
    ly = lx - off[q]
    got = [(int(a), int(b), int(c)) for a, b, c in zip(lx, q, ly)]
    assert len(got) == len(set(got)) and set(got) == expect
    p = pid[ly]
    first = lq != q
    new_group = np.ones(m, bool)
    new_group[1:] = (lx[1:] != lx[:-1]) | (p[1:] != p[:-1])
    assert np.array_equal(first, new_group)
    gid = np.cumsum(first)
    assert len(set(zip(lx[first], p[first]))) == gid[-1]  # a group is never split
    assert np.all((np.diff(q) > 0) | first[1:])  # q ascending within a group
    both = [x for x in set(lx.tolist()) if len(set(p[lx == x].tolist())) > 1]
    assert both  # fluid cells between the two spheres link to both


def test_links_same_sums_on_any_number_of_spans():
    """fill_and_force splits the links into spans of whole fluid cells, one per thread: the
    force and torque sums, the mass sums and the slots written have the same bits with one
    span or five (integer sums, a fluid cell's links in one span)."""
    fl = periodic_fluid(24)
    cp = Coupling(fl, ShapeTable())
    X = np.array([[8.3, 12.1, 11.7], [16.7, 12.4, 11.9], [1.2, 3.5, 20.0]])
    n = len(X)
    rng = np.random.default_rng(5)
    state = (X, np.tile(ROT0, (n, 1)), 0.01 * rng.standard_normal((n, 3)), 0.002 * rng.standard_normal((n, 3)),
             np.zeros(n, np.int64), np.array([3.5, 3.5, 4.0]))
    start(fl, cp, state, u=(0.01, -0.005, 0.002))
    for _ in range(3):
        step(fl, cp, state)
    got = []
    for spans in (1, 5):
        F = fl.F.copy()
        force, torque, acc = np.zeros_like(cp.force), np.zeros_like(cp.torque), np.zeros_like(cp.acc_link)
        acc_t = np.zeros((spans,) + acc.shape, np.int64)
        out = kc.fill_and_force(F, fl.parity * 19 * cp.G, cp.G, cp.dims, *cp._link_args(), cp.rho_wall, cp.galilean,
                                force, torque, acc, acc_t, cp.fs, cp.flag_flat, cp.rho_ref, cp.fs_mass, cp.fs_phi)
        got.append((F, force, torque, acc, out))
    (F1, f1, t1, a1, o1), (F5, f5, t5, a5, o5) = got
    assert np.array_equal(F1, F5) and np.array_equal(a1, a5) and o1 == o5
    assert np.array_equal(f1, f5) and np.array_equal(t1, t5) and np.abs(f1).max() > 0
