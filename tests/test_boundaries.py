"""Boundary conditions: momentum balance on obstacles and walls, pressure- and
velocity-driven channels (lattice units; scenes from fluidcases with dx = 1 mm, dt = 1 ms)."""
import numpy as np
from mpi4py import MPI

from fluidcases import channel
from parlbm import boundaries
from parlbm.runner import Run
from parlbm.scene import scene_from_dict

COMM = MPI.COMM_SELF


def build(d):
    return Run(scene_from_dict(d), COMM, None, progress=False)


def test_obstacle_force_balances_body_force():
    """Steady periodic flow past a sphere between walls: the body force on the fluid equals the
    momentum-exchange force on the walls plus the obstacle (to 1e-6 relative), and the
    obstacle takes a positive drag share."""
    d = channel(H=16, tau=0.9, g_lat=2e-6, nx=24)
    d["domain"]["size"][1] = 0.012
    d["obstacle"] = [{"name": "ball", "shape": "sphere", "center": [0.012, 0.006, 0.008], "radius": 0.004}]
    run = build(d)
    run.run(6000)
    rho, u = run.fluid.moments()
    fluid = run.fluid.flag[1:-1, 1:-1, 1:-1] == boundaries.FLUID
    body = rho[fluid].sum() * 2e-6
    forces = run.fluid.obstacle_forces()
    total = forces[1:].sum(axis=0)
    ball = forces[boundaries.FIRST_OBSTACLE]
    assert abs(total[0] / body - 1) < 1e-6, (total, body)
    assert ball[0] > 0.05 * body
    assert abs(total[1]) < 1e-9 * body and abs(total[2]) < 1e-6 * body
    # series.csv reports it in newtons: F_SI = F_lat * density dx^4 / dt^2
    row = run.diagnostics()
    assert np.isclose(row["obstacle.ball.force_x"], ball[0] * 1000.0 * 1e-12 / 1e-6, rtol=1e-12)


def test_pressure_driven_channel():
    """Pressure faces at x (anti-bounce-back): the fully developed middle of the channel is plane
    Poiseuille for the local pressure gradient (1% of the peak), and the pressure drop over
    the channel is the imposed one within 6% (anti-bounce-back without a non-equilibrium
    correction adds a short entrance layer at each face, measured +4.7% here)."""
    H, L, tau = 12, 40, 1.0
    nu = (tau - 0.5) / 3
    drho = 0.003  # lattice density difference between inlet and outlet
    d = channel(H=H, tau=tau, g_lat=0.0, nx=L)
    d["domain"]["periodic"] = [False, True, False]
    p_in = drho / 3 * 1000.0  # Pa: (rho - 1)/3 * density dx^2/dt^2 with dx/dt = 1 m/s
    d["boundary"] = {"x_min": {"type": "pressure", "value": p_in}, "x_max": {"type": "pressure", "value": 0.0},
                     "z_min": "no_slip", "z_max": "no_slip"}
    run = build(d)
    run.run(int(3 * H * H / nu))
    rho, u = run.fluid.moments()
    line = rho[:, 0, :].mean(axis=1)
    G = -(line[L // 2 + 5] - line[L // 2 - 5]) / 10 / 3
    z = np.arange(H) + 0.5 - H / 2
    prof = u[L // 2, 0, :, 0]
    exact = G / (2 * nu * line[L // 2]) * ((H / 2) ** 2 - z**2)
    assert np.abs(prof - exact).max() < 0.01 * exact.max(), (prof.max(), exact.max())
    assert abs(G * L * 3 / drho - 1) < 0.06, G * L * 3 / drho
    assert abs(u[L // 4 : 3 * L // 4, ..., 1:]).max() < 0.01 * prof.max()  # developed: no cross flow


def test_velocity_inflow_pressure_outlet_mass_flux():
    """Uniform inflow at x_min (velocity bounce-back), pressure outlet at x_max, walls in z: the
    steady mass flux through every cross-section equals the inflow within 1%, and the
    profile develops towards a parabola."""
    H, L, tau, u_in = 10, 60, 0.9, 0.02
    d = channel(H=H, tau=tau, g_lat=0.0, nx=L)
    d["domain"]["periodic"] = [False, True, False]
    d["boundary"] = {"x_min": {"type": "velocity", "value": [u_in, 0.0, 0.0]},
                     "x_max": {"type": "pressure", "value": 0.0}, "z_min": "no_slip", "z_max": "no_slip"}
    run = build(d)
    run.run(8000)
    rho, u = run.fluid.moments()
    flux = (rho[:, 0, :] * u[:, 0, :, 0]).sum(axis=1)
    inflow = u_in * H
    assert np.abs(flux[2:-2] / inflow - 1).max() < 0.01, flux
    prof = u[-10, 0, :, 0]
    assert prof[H // 2] > 1.3 * u_in  # developed: centre faster than the mean


def test_outflow_passes_developed_flow():
    """A body-force channel open at both ends (outflow faces, zero gradient): the developed
    Poiseuille profile leaves unchanged (within 1% of the periodic solution)."""
    H, L, tau, g = 12, 30, 1.0, 1e-6
    nu = (tau - 0.5) / 3
    d = channel(H=H, tau=tau, g_lat=g, nx=L)
    d["domain"]["periodic"] = [False, True, False]
    d["boundary"] = {"x_min": "outflow", "x_max": "outflow", "z_min": "no_slip", "z_max": "no_slip"}
    run = build(d)
    run.run(int(3 * H * H / nu))
    rho, u = run.fluid.moments()
    z = np.arange(H) + 0.5 - H / 2
    exact = g / (2 * nu) * ((H / 2) ** 2 - z**2)
    for i in (0, L // 2, L - 1):
        assert np.abs(u[i, 0, :, 0] - exact).max() < 0.01 * exact.max(), i


def test_free_slip_half_channel():
    """No-slip floor, free-slip top: the half-Poiseuille u = g z (2H - z) / (2 nu) (1% of the peak)."""
    H, tau, g = 12, 1.0, 1e-6
    nu = (tau - 0.5) / 3
    d = channel(H=H, tau=tau, g_lat=g)
    d["boundary"]["z_max"] = "free_slip"
    run = build(d)
    run.run(int(10 * H * H / nu))
    rho, u = run.fluid.moments()
    z = np.arange(H) + 0.5
    exact = g * z * (2 * H - z) / (2 * nu)
    assert np.abs(u[0, 0, :, 0] - exact).max() < 0.01 * exact.max()


def test_mass_budget_closes_with_open_faces():
    """Velocity inflow + pressure outlet: fluid_mass(t) - fluid_mass(0) equals the mass that
    came in through the open faces (series column boundary_mass_in) to round-off."""
    H, L = 10, 30
    d = channel(H=H, tau=0.9, g_lat=0.0, nx=L)
    d["domain"]["periodic"] = [False, True, False]
    d["boundary"] = {"x_min": {"type": "velocity", "value": [0.02, 0.0, 0.0]},
                     "x_max": {"type": "pressure", "value": -1.0}, "z_min": "no_slip", "z_max": "no_slip"}
    run = build(d)
    r0 = run.diagnostics()
    assert r0["boundary_mass_in"] == 0.0
    run.run(500)
    r1 = run.diagnostics()
    gained = r1["fluid_mass"] - r0["fluid_mass"]
    assert abs(r1["boundary_mass_in"]) > 1e-3 * r0["fluid_mass"]  # the budget term is not trivial
    assert abs(gained - r1["boundary_mass_in"]) < 1e-12 * r0["fluid_mass"]


def test_links_of_kept_planes_are_the_built_links():
    """A z re-split's wall links (boundaries.Links with `reuse`: the planes both blocks have
    taken from the last block's links, shifted) are the arrays a build from the flags gives,
    for blocks that move down, up, grow, shrink, and share no plane with the last."""
    d = channel(H=24, nx=12)
    d["domain"]["size"][1] = 0.010
    d["domain"]["periodic"] = [False, False, False]
    d["boundary"] = {"x_min": {"type": "velocity", "value": [0.01, 0.0, 0.0]}, "x_max": "outflow",
                     "y_min": "free_slip", "y_max": "free_slip", "z_min": "no_slip", "z_max": "no_slip"}
    d["obstacle"] = [{"name": "ball", "shape": "sphere", "center": [0.006, 0.005, 0.011], "radius": 0.003}]
    run = build(d)
    flag, bid, table = run.fluid.flag, run.fluid.bid, run.fluid.table

    def block(z0, z1):  # the ghosted block of interior planes z0 <= z < z1 (its ghost planes too)
        return np.asfortranarray(flag[:, :, z0:z1 + 2]), np.asfortranarray(bid[:, :, z0:z1 + 2])

    def arrays(links):
        return {k: v for k, v in vars(links).items() if isinstance(v, np.ndarray)}

    checked = 0
    for (a0, a1), (b0, b1) in [((0, 10), (0, 14)), ((0, 14), (0, 10)), ((8, 24), (5, 24)), ((5, 24), (8, 24)),
                               ((6, 16), (3, 20)), ((3, 20), (6, 16)), ((0, 8), (12, 24)), ((4, 12), (4, 12))]:
        old = boundaries.Links(*block(a0, a1), table)
        new = boundaries.Links(*block(b0, b1), table, reuse=(old, b0 - a0))
        ref = boundaries.Links(*block(b0, b1), table)
        got, want = arrays(new), arrays(ref)
        assert sorted(got) == sorted(want) and len(ref) > 0
        for k in want:
            assert got[k].dtype == want[k].dtype and np.array_equal(got[k], want[k]), ((a0, a1), (b0, b1), k)
        checked += 1
    assert checked == 8
