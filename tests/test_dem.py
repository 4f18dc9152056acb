"""DEM contact physics and integration (serial): Hertz impact, restitution, oblique impact,
free clump rotation, settling bed, column collapse."""
import math

import numpy as np
import pytest

from parlbm import contacts as C
from parlbm.dem import DT_FRACTION, Granular
from parlbm.particles import quat_matrix
from test_dem_scenes import bed, material, scene

R = 0.005  # sphere radius (m)


def pair(v, restitution=1.0, friction=0.5, cv=None):
    """Two equal spheres approaching head-on along x at relative speed v."""
    parts = [{"position": [0.04, 0.05, 0.05], "diameter": 2 * R, "material": "grain", "velocity": [v / 2, 0, 0]},
             {"position": [0.06 + 1e-4, 0.05, 0.05], "diameter": 2 * R, "material": "grain",
              "velocity": [-v / 2, 0, 0]}]
    return scene(materials=[material(restitution=restitution, friction=friction)], particles=parts,
                 cv=cv if cv is not None else v)


def overlap(g):
    s = g.store
    i = np.argsort(s.id[:s.n])
    return 2 * R - np.linalg.norm(s.x[i[1]] - s.x[i[0]])


def collide(g, steps=None):
    """Run until the spheres separate; returns (peak force, contact time by interpolating the
    overlap's zero crossings, relative velocity after)."""
    fmax, t_on, t_off = 0.0, None, None
    prev = overlap(g)
    for _ in range(steps or 100000):
        g.step()
        d = overlap(g)
        fmax = max(fmax, float(np.abs(g.store.f[:2, 0]).max()))
        if prev <= 0 < d and t_on is None:
            t_on = g.time - g.dt * d / (d - prev)
        if prev > 0 >= d and t_on is not None:
            t_off = g.time - g.dt * (-d) / (prev - d)
            break
        prev = d
    for _ in range(3):
        g.step()
    s = g.store
    i = np.argsort(s.id[:s.n])
    return fmax, t_off - t_on, s.v[i[0], 0] - s.v[i[1], 0]


@pytest.mark.parametrize("v", [0.2, 1.0])
def test_hertz_elastic_impact_peak_force_and_duration(v):
    g = Granular(pair(v), None)
    m = g.store.m[0]
    es = g.materials.estar[0, 0]
    tc = C.hertz_time(m / 2, R / 2, es, v)
    fpeak, _ = C.hertz_peak(m / 2, R / 2, es, v)
    assert g.dt == pytest.approx(DT_FRACTION * tc, rel=1e-9)  # automatic step: particle pair is the stiffest
    fmax, dur, vafter = collide(g)
    assert fmax == pytest.approx(fpeak, rel=0.02)
    assert dur == pytest.approx(tc, rel=0.02)
    assert vafter == pytest.approx(-v, rel=1e-3)  # elastic


@pytest.mark.parametrize("e", [0.3, 0.8])
def test_restitution_constant_over_impact_speed(e):
    speeds = [0.1, 0.3, 1.0]
    measured = []
    for v in speeds:
        g = Granular(pair(v, restitution=e, cv=max(speeds)), None)
        _, _, vafter = collide(g)
        measured.append(-vafter / v)
    assert np.allclose(measured, e, rtol=0.02), measured


def test_restitution_on_a_wall():
    for v in (0.1, 1.0):
        sc = scene(materials=[material(restitution=0.5)], cv=1.0,
                   particles=[{"position": [0.05, 0.05, R + 1e-4], "diameter": 2 * R, "material": "grain",
                               "velocity": [0, 0, -v]}])
        g = Granular(sc, None)
        while g.store.v[0, 2] < 0 or g.store.f[0, 2] != 0 or g.step_count < 10:
            g.step()
        assert g.store.v[0, 2] == pytest.approx(0.5 * v, rel=0.02)


def reference_wall_impact(m, inertia, r, vn, vt, es, gs, mu, alpha, dt):
    """The same contact law for a sphere on a plane, integrated independently (RK4, tiny steps):
    returns (vt, vn, w) after the contact."""
    k = 4.0 / 3.0 * es * math.sqrt(r)
    y = np.array([0.0, vn, 0.0, vt, 0.0])  # overlap, its rate, spring, tangential velocity, spin

    def rhs(y):
        d, dd, xi, u, w = y
        if d <= 0:
            return np.array([dd, 0, 0, 0, 0]), 0.0
        fn = max(0.0, k * d ** 1.5 + alpha * math.sqrt(m * k) * d ** 0.25 * dd)
        vc = u - w * (r - d / 2)
        ft = -8 * gs * math.sqrt(r * d) * xi
        slip = abs(ft) > mu * fn
        if slip:
            ft = math.copysign(mu * fn, ft)
        return np.array([dd, -fn / m, 0.0 if slip else vc, ft / m, -(r - d / 2) * ft / inertia]), ft

    t = 0.0
    while True:
        k1, _ = rhs(y)
        k2, _ = rhs(y + dt / 2 * k1)
        k3, _ = rhs(y + dt / 2 * k2)
        k4, _ = rhs(y + dt * k3)
        y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        # keep the spring on the Coulomb limit while sliding (as the DEM law does)
        d = y[0]
        if d > 0:
            fn = max(0.0, k * d ** 1.5 + alpha * math.sqrt(m * k) * d ** 0.25 * y[1])
            kt = 8 * gs * math.sqrt(r * d)
            ft = -kt * y[2]
            if abs(ft) > mu * fn:
                y[2] = -math.copysign(mu * fn, ft) / kt
        t += dt
        if t > 0 and y[0] < 0:
            return y[3], -y[1], y[4]


@pytest.mark.parametrize("vt", [1.0, 0.05])
def test_oblique_impact_on_a_wall(vt):
    """Sliding (vt = 1: vt > 7/2 mu (1 + e) vn) and sticking (vt = 0.05) regimes."""
    vn, e, mu = 0.5, 0.5, 0.3
    # stiff grains (overlap / radius < 1%): the rigid-body impact theory holds to O(delta / R)
    sc = scene(materials=[material(young=1e9, restitution=e, friction=mu)], cv=vn,
               particles=[{"position": [0.03, 0.05, R + 1e-5], "diameter": 2 * R, "material": "grain",
                           "velocity": [vt, 0, -vn]}])
    g = Granular(sc, None)
    m, inertia = g.store.m[0], g.store.inertia[0, 0]
    while g.store.v[0, 2] < 0 or g.store.f[0, 2] != 0 or g.step_count < 10:
        g.step()
    vt2, vn2, w2 = g.store.v[0, 0], g.store.v[0, 2], g.store.w[0, 1]
    assert vn2 == pytest.approx(e * vn, rel=0.02)
    mt = g.materials
    ref = reference_wall_impact(m, inertia, R, vn, vt, mt.estar[0, 1], mt.gstar[0, 1], mu, mt.alpha[0, 1],
                                g.dt / 50)
    jt, jn = m * (vt2 - vt), m * (vn2 + vn)
    if vt > 3.5 * mu * (1 + e) * vn:  # sliding throughout: Coulomb impulse
        assert vt2 == pytest.approx(vt - mu * (1 + e) * vn, rel=0.02)
        assert w2 == pytest.approx(5 * mu * (1 + e) * vn / (2 * R), rel=0.02)
        assert abs(jt) == pytest.approx(mu * jn, rel=0.02)
    else:  # sticking: friction impulse below the Coulomb bound, tangential restitution from the spring
        assert abs(jt) < 0.9 * mu * jn
        beta = -(vt2 - w2 * R) / vt
        assert -1 < beta < 1
        assert w2 * R == pytest.approx(5 / 7 * (1 + beta) * vt, rel=0.02)
    # the same contact law resolved 50x finer: sliding agrees to 0.1%; sticking to 1% (vt) and
    # 3% (spin) at the default step t_c/30 (the tangential oscillation is 1.7x faster than the
    # normal one), converging with the step (0.3% at t_c/1000)
    assert vt2 == pytest.approx(ref[0], rel=0.02)
    assert w2 == pytest.approx(ref[2], rel=0.02 if vt > 0.5 else 0.04)


def test_free_clump_conserves_energy_and_angular_momentum():
    """Asymmetric clump spinning freely (no gravity, no contacts): torque-free precession."""
    comps = [[0, 0, 0, 1.0], [1.4, 0, 0, 0.7], [0, 1.1, 0.3, 0.5]]
    g_ = {"material": "grain", "shape": "clump", "components": comps, "diameter": 0.01, "count": 1,
          "region": {"shape": "box", "min": [0.03, 0.03, 0.03], "max": [0.07, 0.07, 0.07]}}
    sc = scene(groups=[g_])
    g = Granular(sc, None, dt=2e-4)
    s = g.store
    s.w[0] = [3.0, 20.0, 2.0]  # near the intermediate axis: strongly non-uniform rotation

    def invariants():
        Rm = quat_matrix(s.q[0])
        wb = Rm.T @ s.w[0]
        return 0.5 * np.sum(s.inertia[0] * wb ** 2), Rm @ (s.inertia[0] * wb)

    e0, l0 = invariants()
    w_first = s.w[0].copy()
    turned = 0.0
    for _ in range(10):
        g.run(1000)
        turned = max(turned, np.arccos(np.dot(s.w[0], w_first) / np.linalg.norm(s.w[0]) / np.linalg.norm(w_first)))
    e1, l1 = invariants()
    assert g.step_count == 10000
    assert abs(e1 / e0 - 1) < 1e-6
    assert np.linalg.norm(l1 - l0) / np.linalg.norm(l0) < 1e-6
    assert turned > 0.2  # the angular velocity precesses in the world frame


def test_verlet_alternative_runs_and_conserves_energy_roughly():
    g = Granular(pair(0.5), None, integrator="verlet")
    _, dur, vafter = collide(g)
    assert vafter == pytest.approx(-0.5, rel=2e-3)


def test_rest_state_restart_is_exact():
    sc = bed(n=300)
    a = Granular(sc, None)
    a.run(150)
    st = a.state()
    b = Granular(sc, None)
    b.load_state(st)
    a.run(100)
    b.run(100)
    ia, ib = np.argsort(a.store.id[:a.store.n]), np.argsort(b.store.id[:b.store.n])
    assert np.array_equal(a.store.x[ia], b.store.x[ib])
    assert np.array_equal(a.store.hxi[ia], b.store.hxi[ib])


def test_packed_bed_reaches_rest():
    """The 2000-sphere bed (tests/mpi/test_dem_mpi.py runs it on 2, 3 ranks) settles: kinetic
    energy down by more than 4 orders of magnitude from its peak, half the grains still to
    within 0.02% and 99% to within 0.2% of a diameter over the last 250 steps (no rolling friction: a few surface
    grains may keep rolling), none lost, none below the floor."""
    g = Granular(bed(), None)
    ke = []
    for _ in range(48):
        x0, i0 = g.store.x[:g.store.n].copy(), g.store.id[:g.store.n].copy()
        g.run(250)
        ke.append(g.diagnostics()["particle_kinetic_energy"])
    s = g.store
    o0, o1 = np.argsort(i0), np.argsort(s.id[:s.n])
    disp = np.linalg.norm(s.x[:s.n][o1] - x0[o0], axis=1)
    disp = np.minimum(disp, 0.08 - disp)  # periodic wrap of a grain in x
    assert ke[-1] < 1e-4 * max(ke), ke
    # measured: median 0.15 um, 99% 2.9 um (0.12% of a diameter), max 38 um (a rolling grain)
    assert np.median(disp) < 5e-7 and np.quantile(disp, 0.99) < 5e-6, np.quantile(disp, [0.5, 0.99, 1.0])
    assert g.diagnostics()["particle_count"] == 2000
    assert (s.x[:s.n, 2] - s.radius[:s.n]).min() > -1e-4  # nobody sank into the floor


D = 0.002         # mean grain diameter of the column (m)
BED_D = 0.0019    # grains of the rough bed, glued to the floor
ROLLING = 0.15    # rolling friction of the grains (spheres standing in for angular sand)
N_WIDE = 20       # default column length L_i in mean diameters


def _cells(v, dx=0.002):
    """v rounded up to whole cells of dx (the scene's domain size)."""
    return dx * math.ceil(v / dx - 1e-9)


def column(aspect, gate=True, nw=None):
    """Quasi-2D column (periodic in y, 5 grains thick) of length L_i = nw d (default N_WIDE)
    against the x_min wall, behind a gate, on a rough bed: one layer of fixed grains (material
    "base") covering the floor over L_i (1.5 + 2.5 a), beyond the run-out."""
    li, thick = (nw or N_WIDE) * D, 5 * D
    n = int(0.6 * li * thick * aspect * li / (np.pi / 6 * D ** 3))  # settles to a solid fraction ~0.6
    per_layer = int(li / 0.0022) * int(thick / 0.0022)               # lattice sites of spacing 2.2 mm
    top = (n // per_layer + 2) * 0.0022
    g = {"material": "grain", "shape": "sphere", "count": n, "placement": "lattice", "seed": 1,
         "psd": {"diameters": [0.0018, 0.002, 0.0022], "mass_fractions": [0.3, 0.4, 0.3]},
         "region": {"shape": "box", "min": [0.0, 0.0, 0.002], "max": [li, thick, 0.002 + top]}}
    site = BED_D * (1 + 1e-6)
    length = li * (1.5 + 2.5 * aspect)
    nb = int((length - BED_D) / site + 1) * int((thick - BED_D) / site + 1)
    bed = {"material": "base", "shape": "sphere", "count": nb, "placement": "lattice", "diameter": BED_D,
           "region": {"shape": "box", "min": [0.0, 0.0, 0.0], "max": [length, thick, BED_D + 1e-6]}}
    mats = [material(young=1e6, restitution=0.5, friction=0.5), material(name="base", young=1e6, restitution=0.5,
                                                                        friction=0.5)]
    size = (_cells(length + 0.01), thick, _cells(max(0.1, 0.002 + top + 0.02)))
    gate_box = {"name": "gate", "shape": "box", "min": [li, 0.0, 0.0], "max": [li + 0.004, thick, size[2]]}
    obst = [gate_box] if gate else []
    return scene(size=size, dx=0.002, periodic=(False, True, False), gravity=(0, 0, -9.81),
                 materials=mats, groups=[g, bed], obstacles=obst)


def front(x, r, li, gap=D):
    """Front of a deposit: right edge of the last grain of the contiguous deposit, which ends
    at the first gap wider than one diameter between grains neighbouring along x (over the
    5-grain thickness); grains that ran away beyond such a gap do not count."""
    o = np.argsort(x)
    xs, edge = x[o], x[o] + r[o]
    k = np.flatnonzero((np.diff(xs) > gap) & (xs[:-1] > li))
    return edge[k[0]] if len(k) else edge[-1]


def collapse(aspect, nw=None, settle=40000):
    """Settle behind the gate (until the kinetic energy is below 1e-6 J: the rattling left is
    1e-4 of the energy the collapse releases), remove the gate (restart without the obstacle),
    run for 8 sqrt(H_i / g) (the front stops after about 4 sqrt(H_i / g)). Returns (measured
    aspect ratio H_i / L_i, normalised run-out (L_f - L_i) / L_i, H_i / d, grain count)."""
    li = (nw or N_WIDE) * D
    kw = {"rolling_friction": ROLLING, "fixed_material": "base"}
    a = Granular(column(aspect, nw=nw), None, **kw)
    for _ in range(settle // 1000):
        a.run(1000)
        if a.diagnostics()["particle_kinetic_energy"] < 1e-6:
            break
    st = a.state()
    p = st["particles"][st["particles"]["mat"] == 0]
    hi = np.quantile(p["x"][:, 2] + p["radius"], 0.995) - 0.002  # height above the bed
    b = Granular(column(aspect, gate=False, nw=nw), None, dt=a.dt, **kw)
    b.load_state(st)
    b.run(int(8 * math.sqrt(hi / 9.81) / b.dt))
    s, n = b.store, b.store.n
    grain = s.mat[:n] == 0
    return hi / li, (front(s.x[:n, 0][grain], s.radius[:n][grain], li) - li) / li, hi / D, len(p)


LUBE, LAJEUNESSE = 1.2, 1.8  # linear-regime coefficients: sand, sugar, rice (Lube); glass beads (Lajeunesse)


@pytest.mark.slow
@pytest.mark.timeout(1800)  # 11 min on one core
def test_column_collapse_runout_follows_the_linear_regime():
    """(L_f - L_i)/L_i = lambda a, the linear regime of quasi-2D column collapses, with a
    material-dependent lambda: 1.2 for a < 1.8 (Lube et al. 2005, PRE 72, 041301: sand, sugar,
    rice) to 1.8 for a < 3 (Lajeunesse et al. 2005, Phys. Fluids 17, 103302: glass beads, the
    closest to these spheres); both as tabulated by Lagree, Staron & Popinet (2011, JFM 686,
    eq. 3.1). Set-up in the README ("Column collapse"): periodic across the channel, rough bed
    of glued grains, front at the end of the contiguous deposit. lambda depends on the column
    height in grains up to H_i ~ 20 d (at a = 0.5, L_i = 20 d (H_i = 11 d) runs out 20-30%
    less than L_i = 40 d; at a = 1, L_i = 30 d gives 1.58, 5% above 20 d), so every column is
    at least 20 d high: a = 0.5 with L_i = 40 d, a = 1 and 1.5 with L_i = 20 d (4583, 2291,
    3437 grains). Asserted: each lambda and the fit through the origin inside the published
    range 1.2 - 1.8; linear: the power-law exponent of the run-out in a within 0.15 of 1 and
    lambda constant within 15%."""
    res = [collapse(0.5, nw=40), collapse(1.0, nw=20), collapse(1.5, nw=20)]
    a, y, h, n = (np.array(v) for v in zip(*res))
    lam = y / a
    assert np.all(np.abs(a / np.array([0.5, 1.0, 1.5]) - 1.04) < 0.06), res  # settled aspect ratios
    assert np.all(h > 20) and np.all(n > 2000), res
    # measured: a = 0.526, 1.052, 1.532 -> lambda = 1.642, 1.511, 1.625; fit through the origin
    # 1.593 (-11.5% from Lajeunesse's 1.8, +33% from Lube's 1.2); with an intercept: slope 1.612,
    # intercept -0.024; exponent 0.976; max/min lambda 1.087
    assert np.all((lam > LUBE) & (lam < LAJEUNESSE)), (a, lam)
    fit = np.dot(a, y) / np.dot(a, a)
    slope, icpt = np.polyfit(a, y, 1)
    exponent = np.polyfit(np.log(a), np.log(y), 1)[0]
    print("a", a, "lambda", lam, "H/d", h, "grains", n, "fit", fit, "slope", slope, "intercept", icpt,
          "exponent", exponent)
    assert LUBE < fit < LAJEUNESSE, (a, lam, fit)
    assert abs(exponent - 1) < 0.15 and lam.max() < 1.15 * lam.min(), (a, lam, slope, icpt, exponent)
    # regression bounds, closer than the published range: within 5% of the measured lambdas
    # (1.642, 1.511, 1.625) and of the measured fit 1.593
    assert np.all(np.abs(lam / np.array([1.642, 1.511, 1.625]) - 1) < 0.05), lam
    assert abs(fit / 1.593 - 1) < 0.05, fit


def test_substeps_and_dt_change_keep_free_flight_exact():
    """Gear integrates constant gravity exactly, also across a change of step (rescaled derivatives)."""
    sc = scene(gravity=(0.0, 0.0, -9.81), particles=[{"position": [0.05, 0.05, 0.09], "diameter": 0.004,
                                                        "material": "grain", "velocity": [0.1, 0, 0]}])
    g = Granular(sc, None)
    dt0 = g.dt
    n = g.substeps(7.3 * dt0)
    assert n == 8 and g.dt == pytest.approx(7.3 * dt0 / 8) and g.dt <= dt0
    g.run(100)
    g.set_dt(dt0 / 3)
    g.run(100)
    t = g.time
    assert g.store.x[0, 2] == pytest.approx(0.09 - 0.5 * 9.81 * t * t, abs=1e-12)
    assert g.store.x[0, 0] == pytest.approx(0.05 + 0.1 * t, abs=1e-12)
    assert g.store.v[0, 2] == pytest.approx(-9.81 * t, rel=1e-9)


@pytest.mark.parametrize("obstacle, start, vel", [
    ({"name": "box", "shape": "box", "min": [0.06, 0.0, 0.0], "max": [0.08, 0.1, 0.1]}, [0.054, 0.05, 0.05], [1, 0, 0]),
    ({"name": "pier", "shape": "cylinder", "base": [0.05, 0.05, 0.0], "axis": "z", "radius": 0.01, "height": 0.1},
     [0.05, 0.034, 0.05], [0, 1, 0]),
    ({"name": "ball", "shape": "sphere", "center": [0.05, 0.05, 0.05], "radius": 0.01}, [0.05, 0.05, 0.034],
     [0, 0, 1])], ids=["box", "cylinder", "sphere"])
def test_obstacles_reflect_with_the_restitution(obstacle, start, vel):
    sc = scene(materials=[material(restitution=0.6)], obstacles=[obstacle], cv=0.5,
               particles=[{"position": start, "diameter": 0.01, "material": "grain",
                           "velocity": list(0.5 * np.array(vel, float))}])
    g = Granular(sc, None)
    a = int(np.argmax(vel))
    while g.store.v[0, a] > 0 or np.any(g.store.f[0] != 0):
        g.step()
    assert g.store.v[0, a] == pytest.approx(-0.6 * 0.5, rel=0.02)
    g.run(20)
    assert g.diagnostics()["contact_count"] == 0
