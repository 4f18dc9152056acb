"""Rheology (local relaxation time) and Smagorinsky LES against analytical flows.

Lattice units unless stated. Channels: fluidcases.channel (walls at z, periodic x and y,
body force along x, dx = dt = 1 ms so lattice values are round), H = 24 cells across
(half-width h = 12), one thread (the runs are tiny; threads only add barriers).

`rheo_run` builds a Run whose rheology phase comes from the scene (the path users get).
"""
import copy
import math
import types

import numba
import numpy as np
import pytest
from mpi4py import MPI

from fluidcases import channel
from parlbm import boundaries
from parlbm.kernels.codegen_rheology import rheology_kernels
from parlbm.lattice import C, Q
from parlbm.rheology import (A_OF_PNORM, BINGHAM, HERSCHEL_BULKLEY, NPARAMS, P_CS2, P_K,
                             P_N, P_TAU0, P_TAU_Y, POWER_LAW, Rheology, local_tau, pneq_norm)
from parlbm.fluid import Fluid
from parlbm.phases import TimeStep
from parlbm.runner import Run
from parlbm.scene import scene_from_dict
from parlbm.units import LatticeParams

COMM = MPI.COMM_SELF
H = 24
h = H / 2
DX = DT = 1e-3
RHO_SI = 1000.0


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    old = numba.get_num_threads()
    numba.set_num_threads(1)
    yield
    numba.set_num_threads(old)


# -- harness ------------------------------------------------------------------------------

def rheo_run(d):
    """(Run, Rheology) of a scene dict: the Run builds its rheology from the scene (the
    integrated path users get)."""
    run = Run(scene_from_dict(d), COMM, None, progress=False)
    assert run.rheology is not None or d["fluid"]["rheology"] == "newtonian"
    return run, run.rheology


def tau_column(run):
    """tau of the cells of one z column (interior), from the flat ghosted tau field."""
    return run.fluid.tau_field.reshape(run.fluid.shape, order="F")[1, 1, 1:-1].copy()


def shear_rate_column(run):
    f = run.fluid
    gd = f.rheology.shear_rate_si(f.F, f.parity * Q * f.G, f.shape, f.g, f.flag, boundaries.FLUID, f.tau_field)
    return gd[0, 0, :] * run.units.dt  # lattice


def zc():
    """Cell-centre coordinate across the channel, origin at the mid-plane."""
    return np.arange(H) + 0.5 - h


def stress_lat_to_si(s):
    return s * RHO_SI * DX**2 / DT**2


def consistency_si(K_lat, n):
    return K_lat * RHO_SI * DX**2 / DT ** (2.0 - n)


def nonnewtonian_channel(G, fluid):
    d = channel(H=H, tau=0.8, g_lat=G)
    d["fluid"] = dict({"density": RHO_SI, "collision": "trt"}, **fluid)
    return d


def pulled(fluid):
    """Pre-collision populations [q, i, j, k] of the interior (numpy, independent of the kernels)."""
    cp = fluid.copy(fluid.parity)
    nx, ny, nz = fluid.shape
    out = np.empty((Q, nx - 2, ny - 2, nz - 2))
    for q in range(Q):
        cx, cy, cz = C[q]
        out[q] = cp[q, 1 - cx:nx - 1 - cx, 1 - cy:ny - 1 - cy, 1 - cz:nz - 1 - cz]
    return out


def pneq_numpy(f, g, corrected=True):
    """|P| and rho per cell from populations f[q, ...] (numpy)."""
    rho = f.sum(axis=0)
    Cf = C.astype(float)
    Fo = [rho * gi for gi in g]
    u = [(np.tensordot(Cf[:, a], f, axes=(0, 0)) + 0.5 * Fo[a]) / rho for a in range(3)]
    tot = 0.0
    for a in range(3):
        for b in range(3):
            m = np.tensordot(Cf[:, a] * Cf[:, b], f, axes=(0, 0))
            p = m - rho * u[a] * u[b] - (rho / 3 if a == b else 0.0)
            if corrected:
                p = p + 0.5 * (u[a] * Fo[b] + u[b] * Fo[a])
            tot = tot + p * p
    return np.sqrt(tot), rho


# -- the local solve ------------------------------------------------------------------------

def reference_tau(A, rho, tau_y, K, n, cs2):
    """Root of the stress balance tau_y + K g^n + rho cs2 g^2 + rho g/6 = rho A/3 by bisection;
    tau = A / g. inf where unyielded."""
    c = rho * A / 3.0 - tau_y
    if c <= 0:
        return math.inf
    lo, hi = 0.0, 2.0 * A
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if tau_y + K * mid**n + rho * cs2 * mid * mid + rho * mid / 6.0 - rho * A / 3.0 > 0:
            hi = mid
        else:
            lo = mid
    return A / (0.5 * (lo + hi))


def params_of(model, tau0=0.8, tau_y=0.0, K=0.0, n=1.0, cs2=0.0):
    p = np.zeros(NPARAMS)
    p[0], p[1], p[2] = 0.505, 5.0, 3.0 / 16.0
    p[P_TAU0], p[P_TAU_Y], p[P_K], p[P_N], p[P_CS2] = tau0, tau_y, K, n, cs2
    return p


def test_closed_forms_solve_the_implicit_relation():
    """Bingham / Newtonian+LES closed forms: tau = 1/2 + 3 nu(gamma_dot = A/tau) to round-off."""
    rng = np.random.default_rng(1)
    for _ in range(200):
        A = 10 ** rng.uniform(-6, -1)
        rho = rng.uniform(0.9, 1.1)
        tau0 = rng.uniform(0.51, 2.0)
        tau_y = rng.uniform(0, 0.3) * rho * A
        cs2 = rng.choice([0.0, rng.uniform(0, 0.5)])
        nu_p = (tau0 - 0.5) / 3
        pn = A * rho / A_OF_PNORM
        t = local_tau(pn, rho, 1.0, BINGHAM, params_of("bingham", tau0, tau_y, cs2=cs2))
        g = A / t
        assert t == pytest.approx(0.5 + 3 * (nu_p + tau_y / (rho * g) + cs2 * g), rel=1e-12)
        # Hou et al. 1996 form for the Newtonian + LES case
        t = local_tau(pn, rho, 1.0, 0, params_of("newtonian", tau0, cs2=cs2))
        assert t == pytest.approx(0.5 * (tau0 + math.sqrt(tau0**2 + 18 * math.sqrt(2) * cs2 * pn / rho)), rel=1e-13)
    # unyielded: rho A <= 3 tau_y
    assert local_tau(1e-4 / A_OF_PNORM, 1.0, 1.0, BINGHAM, params_of("bingham", tau_y=1e-4 / 3)) == math.inf


@pytest.mark.parametrize("n", [0.3, 0.5, 1.0, 1.5, 2.0])
@pytest.mark.parametrize("yield_frac", [0.0, 0.5])
def test_newton_convergence(n, yield_frac):
    """The Newton solve from a start 10x off (either side) reaches 1e-8; from the previous
    step's tau (a start 1% off) NEWTON_TOL."""
    rng = np.random.default_rng(2)
    worst_cold = worst_warm = 0.0
    for _ in range(100):
        A = 10 ** rng.uniform(-5, -1.5)
        rho = rng.uniform(0.95, 1.05)
        tau_ref_target = rng.uniform(0.55, 3.0)  # choose K so that tau* lands in a useful range
        g = A / tau_ref_target
        nu = (tau_ref_target - 0.5) / 3
        stress = rho * nu * g
        tau_y = yield_frac * stress
        K = (stress - tau_y) / g**n
        cs2 = rng.choice([0.0, 0.1])
        exact = reference_tau(A, rho, tau_y, K, n, cs2)
        pn = A * rho / A_OF_PNORM
        p = params_of("hb", tau_y=tau_y, K=K, n=n, cs2=cs2)
        model = HERSCHEL_BULKLEY if tau_y > 0 else POWER_LAW
        for start in (exact * 10, max(0.5 + (exact - 0.5) / 10, 0.5001)):
            worst_cold = max(worst_cold, abs(local_tau(pn, rho, start, model, p) / exact - 1))
        worst_warm = max(worst_warm, abs(local_tau(pn, rho, exact * 1.01, model, p) / exact - 1))
    assert worst_cold < 1e-8, worst_cold
    assert worst_warm < 1e-9, worst_warm  # early exit at a relative step of NEWTON_TOL = 1e-10


def test_kernel_tau_matches_local_tau():
    """The generated kernel's P (six components, Guo-corrected), A and Newton solve agree
    with local_tau applied to a numpy evaluation of the same populations."""
    n, K, G = 0.5, 0.00866, 6.25e-5
    d = nonnewtonian_channel(G, {"rheology": "herschel_bulkley", "consistency": consistency_si(K, n),
                                 "flow_index": n, "yield_stress": stress_lat_to_si(G * 3.0)})
    run, rheo = rheo_run(d)
    run.run(300)
    f = pulled(run.fluid)
    pn, rho = pneq_numpy(f, run.fluid.g)
    tau_prev = run.fluid.tau_field.reshape(run.fluid.shape, order="F")[1:-1, 1:-1, 1:-1].copy()
    expect = np.clip(rheo.tau_unclipped(pn, rho, tau_prev), rheo.tau_min, rheo.tau_max)
    run.run(1)
    got = run.fluid.tau_field.reshape(run.fluid.shape, order="F")[1:-1, 1:-1, 1:-1]
    assert np.abs(got / expect - 1).max() < 1e-10
    # the njit helper for other kernels agrees too
    pn2 = np.array([pneq_norm(f[:, 0, 0, k].copy(), *(rho[0, 0, k] * gi for gi in run.fluid.g))[0]
                    for k in range(H)])
    assert np.abs(pn2 - pn[0, 0, :]).max() <= 1e-12 * pn.max()


# -- Newtonian through the rheology path -------------------------------------------------------

@pytest.mark.parametrize("collision", ["trt", "bgk"])
def test_newtonian_through_rheology_path_is_bit_identical(collision):
    """Smagorinsky with cs = 0 and Bingham with tau_y = 0 reproduce the constant-tau kernel."""
    d = channel(H=H, tau=0.8, collision=collision, g_lat=2e-5)
    ref = Run(scene_from_dict(d), COMM, None, progress=False)
    ref.run(200)
    les = Run(scene_from_dict(d), COMM, None, progress=False)
    fl = les.fluid  # the same fluid, built with a cs = 0 Smagorinsky rheology (the scene refuses cs = 0)
    rheo0 = Rheology(model="newtonian", tau0=les.units.tau, cs=0.0, collision=collision)
    les.fluid = les.fluid_phase.fluid = Fluid(fl.sub, fl.flag, fl.bid, fl.table, fl.tau, collision, fl.g, fl.dtype,
                                              rheology=rheo0)
    les.timestep = TimeStep(les.phases)  # the time step of the swapped fluid
    les.fluid.initialise(rho=les.fluid_phase._hydrostatic_rho())
    les.run(200)
    assert np.array_equal(les.fluid.F, ref.fluid.F), np.abs(les.fluid.F - ref.fluid.F).max()
    db = nonnewtonian_channel(2e-5, {"rheology": "bingham", "plastic_viscosity": d["fluid"]["viscosity"],
                                     "yield_stress": 0.0, "collision": collision})
    bing, rheo = rheo_run(db)
    assert rheo.tau0 == ref.units.tau
    bing.run(200)
    assert np.array_equal(bing.fluid.F, ref.fluid.F), np.abs(bing.fluid.F - ref.fluid.F).max()
    assert bing.fluid.clipped.sum() == 0 and np.all(tau_column(bing) == ref.units.tau)


# -- Bingham plane Poiseuille --------------------------------------------------------------------

@pytest.mark.parametrize("y0_frac, tau_max", [(0.25, 5.0), (0.5, 50.0)])
def test_bingham_poiseuille(y0_frac, tau_max):
    """Plug half-width y0 = tau_y / G and the profile (REFERENCES) within 3%; clipping reported.

    tau_max = 5 (default) resolves the plug as a fluid of nu = 1.5: its velocity excess is
    ~ (nu_p/nu_max) (y0/(h - y0))^2 of the plug velocity (0.7% at y0 = h/4, 6.7% at h/2), so
    the wide plug uses tau_max = 50 (0.6%)."""
    nu_p = 0.1
    G = 3.5e-5
    y0 = y0_frac * h
    tau_y = G * y0
    mu_p_si = RHO_SI * nu_p * DX**2 / DT
    d = nonnewtonian_channel(G, {"rheology": "bingham", "plastic_viscosity": mu_p_si,
                                 "yield_stress": stress_lat_to_si(tau_y), "tau_max": tau_max})
    run, rheo = rheo_run(d)
    assert rheo.tau_y == pytest.approx(tau_y, rel=1e-12)
    run.run(5000)
    u = run.fluid.moments()[1][0, 0, :, 0]
    y = zc()
    ay = np.abs(y)
    exact = np.where(ay >= y0, G * (h * h - y * y) / (2 * nu_p) - tau_y * (h - ay) / nu_p, G * (h - y0) ** 2 / (2 * nu_p))
    err = np.abs(u - exact).max() / exact.max()
    assert err < 0.03, err
    # shear rate from the non-equilibrium populations: (G|y| - tau_y)/nu_p outside the plug, ~0 in it
    gd = shear_rate_column(run)
    gd_exact = np.maximum(G * ay - tau_y, 0.0) / nu_p
    assert np.abs(gd - gd_exact).max() < 0.03 * gd_exact.max()
    # plug half-width: zero of the straight line through the yielded shear rates
    yielded = gd > 0.05 * gd.max()
    slope, icpt = np.polyfit(ay[yielded], gd[yielded], 1)
    y0_fit = -icpt / slope
    assert abs(y0_fit - y0) < 0.03 * h, (y0_fit, y0)
    # unyielded cells sit at tau_max: their count is the plug width (to the cell)
    clipped = int(run.fluid.clipped.sum())
    per_column = clipped / (run.fluid.fluid_cells / H)
    assert abs(per_column / 2 - y0) <= 0.5, (per_column, y0)
    assert np.all(tau_column(run)[ay < y0] == tau_max)
    # apparent viscosity output (Pa s) at the wall cell: mu_p + tau_y / gamma_dot
    mu_wall = rheo.viscosity_si(tau_column(run)[0])
    gd_wall_si = gd_exact[0] / DT
    assert mu_wall == pytest.approx(mu_p_si + stress_lat_to_si(tau_y) / gd_wall_si, rel=0.03)


def test_clipping_is_reported():
    """At rest a Bingham fluid is unyielded everywhere: all cells clip at tau_max; a power law
    with n > 1 clips at tau_min where the shear is low."""
    G = 3.5e-5
    d = nonnewtonian_channel(G, {"rheology": "bingham", "plastic_viscosity": RHO_SI * 0.1 * DX**2 / DT,
                                 "yield_stress": stress_lat_to_si(G * 3.0)})
    run, rheo = rheo_run(d)
    run.run(1)
    assert run.fluid.clipped.sum() == run.fluid.fluid_cells  # the first step: no strain anywhere
    run.run(300)
    frac = run.fluid.clipped.sum() / run.fluid.fluid_cells
    assert 0 < frac < 1
    n, K = 1.5, 2.32
    d = nonnewtonian_channel(5.2e-5, {"rheology": "power_law", "consistency": consistency_si(K, n), "flow_index": n,
                                      "tau_min": 0.7})
    run, rheo = rheo_run(d)
    run.run(2000)
    tau = tau_column(run)
    assert run.fluid.clipped.sum() > 0
    assert tau.min() == 0.7 and np.count_nonzero(tau == 0.7) * (run.fluid.fluid_cells // H) == run.fluid.clipped.sum()


# -- power law plane Poiseuille -------------------------------------------------------------------

@pytest.mark.parametrize("n, K, G, steps", [(0.5, 0.00866, 6.25e-5, 6000), (1.5, 2.32, 5.2e-5, 4000)])
def test_power_law_poiseuille(n, K, G, steps):
    """u = n/(n+1) (G/K)^(1/n) (h^((n+1)/n) - |y|^((n+1)/n)) within 3% of u_max (wall tau
    ~0.8 / 0.95; n = 0.5 clips the centre cells at tau_max, where the shear vanishes)."""
    d = nonnewtonian_channel(G, {"rheology": "power_law", "consistency": consistency_si(K, n), "flow_index": n})
    run, rheo = rheo_run(d)
    assert rheo.K == pytest.approx(K, rel=1e-12)
    run.run(steps)
    u = run.fluid.moments()[1][0, 0, :, 0]
    ay = np.abs(zc())
    m = (n + 1) / n
    exact = n / (n + 1) * (G / K) ** (1 / n) * (h**m - ay**m)
    err = np.abs(u - exact).max() / exact.max()
    assert err < 0.03, err
    gd = shear_rate_column(run)
    gd_exact = (G * ay / K) ** (1 / n)
    assert np.abs(gd - gd_exact).max() < 0.03 * gd_exact.max()


def test_herschel_bulkley_poiseuille():
    """HB (n = 0.5) channel: u = n/(n+1) K^(-1/n)/G [(G h - tau_y)^m - (G|y| - tau_y)^m], m = (n+1)/n.

    With n < 1 the apparent viscosity stays above nu_max over ~1.5 cells beyond the yield
    surface, so the default tau_max = 5 gives 2.7%; tau_max = 50 gives 0.6%."""
    n, K, G = 0.5, 0.00866, 6.25e-5
    y0 = 3.0
    tau_y = G * y0
    d = nonnewtonian_channel(G, {"rheology": "herschel_bulkley", "consistency": consistency_si(K, n),
                                 "flow_index": n, "yield_stress": stress_lat_to_si(tau_y), "tau_max": 50.0})
    run, rheo = rheo_run(d)
    run.run(5000)
    u = run.fluid.moments()[1][0, 0, :, 0]
    ay = np.maximum(np.abs(zc()), y0)
    m = (n + 1) / n
    exact = n / (n + 1) * K ** (-1 / n) / G * ((G * h - tau_y) ** m - (G * ay - tau_y) ** m)
    err = np.abs(u - exact).max() / exact.max()
    assert err < 0.03, err


# -- Smagorinsky --------------------------------------------------------------------------------

def smagorinsky_poiseuille(G, nu0, cs):
    """Stress balance G|y| = (nu0 + cs^2 gd) gd: gd(y), then u(y) = int_|y|^h gd."""
    s = np.linspace(0.0, h, 200001)
    gd = (-nu0 + np.sqrt(nu0**2 + 4 * cs**2 * G * s)) / (2 * cs**2)
    cum = np.concatenate(([0.0], np.cumsum(0.5 * (gd[1:] + gd[:-1]) * np.diff(s))))
    return lambda y: cum[-1] - np.interp(np.abs(y), s, cum)


def test_smagorinsky_raises_tau_where_shear_is_high():
    tau0, cs, G = 0.65, 1.0, 3.5e-5
    nu0 = (tau0 - 0.5) / 3
    d = channel(H=H, tau=tau0, g_lat=G)
    d["fluid"]["les"] = {"model": "smagorinsky", "cs": cs}
    run, rheo = rheo_run(d)
    assert rheo.model == "newtonian" and rheo.cs == cs
    run.run(6000)
    tau = tau_column(run)
    half = tau[: H // 2]  # wall (k = 0) to centre
    assert np.all(tau >= tau0)
    assert np.all(np.diff(half) < 0)  # highest at the wall, where the shear is highest
    A = shear_rate_column(run) * tau  # gamma_dot * tau of the populations the next step collides
    run.run(1)
    tau = tau_column(run)
    assert np.abs(tau - tau0 - 3 * cs**2 * A / tau).max() < 1e-12  # nu_t = cs^2 |S|, |S| = A / tau
    u = run.fluid.moments()[1][0, 0, :, 0]
    y = zc()
    exact = smagorinsky_poiseuille(G, nu0, cs)(y)
    newton = G * (h * h - y * y) / (2 * nu0)
    err = np.abs(u - exact).max() / exact.max()
    assert err < 0.03, err
    assert np.abs(newton - exact).max() / exact.max() > 0.05  # the eddy viscosity matters here


def test_guo_correction_removes_spurious_shear():
    """Uniformly accelerated fluid (periodic box, no strain): the force-corrected P vanishes,
    the uncorrected Pi^neq reports a shear rate ~ |u| |F|."""
    d = channel(H=H, tau=0.8, g_lat=1e-4)
    d["domain"]["periodic"] = [True, True, True]
    del d["boundary"]
    run = Run(scene_from_dict(d), COMM, None, progress=False)
    run.run(200)
    f = run.fluid
    f_pull = pulled(f)
    pn_c, rho = pneq_numpy(f_pull, f.g, corrected=True)
    pn_u, _ = pneq_numpy(f_pull, f.g, corrected=False)
    rheo = Rheology(model="newtonian", tau0=run.units.tau, cs=0.1, dt=DT)
    gd = rheo.shear_rate_si(f.F, f.parity * Q * f.G, f.shape, f.g, f.flag, boundaries.FLUID,
                            np.full(f.G, run.units.tau)) * DT
    u = run.fluid.moments()[1][..., 0].mean()
    assert u > 0.015
    assert np.abs(gd - A_OF_PNORM * pn_c / rho / run.units.tau).max() < 1e-14
    assert pn_c.max() < 1e-8 * pn_u.min(), (pn_c.max(), pn_u.min())  # measured: 1e-16 vs 2e-6
