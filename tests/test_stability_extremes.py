"""Stability at the extremes: each regime either runs stable and accurate within a stated
tolerance, or is refused before the run (`check` and `Run` alike: StabilityError, exit code 3,
with the limit and a fix), or stops at once with a diagnosis (InstabilityError: the step, the
cell, its position and values). Never a silent NaN. The outcomes are the stability map of
docs/study.md; the tolerances are about 1.3 times the errors measured.

Flows (lattice units, dx = dt = 1, density 1):
- shear wave u_x = U sin(k z) in a periodic 1 x 1 x L box: amplitude decays as exp(-nu k^2 t);
- Taylor-Green vortex (32 x 32 x 2, periodic): amplitude decays as exp(-2 nu k^2 t), with
  the velocity gradients and the nonlinearity that make tau -> 1/2 and high Mach fail.
"""
import math
import os

import numpy as np
import pytest
from mpi4py import MPI

from fluidcases import channel
from parlbm.errors import InstabilityError, StabilityError
from parlbm.runner import Run
from parlbm.scene import scene_from_dict
from parlbm.units import LatticeParams, assess

COMM = MPI.COMM_SELF
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def periodic_box(size, tau, collision, U, les=None, **fluid):
    d = {"name": "box", "domain": {"size": [float(s) for s in size], "dx": 1.0, "periodic": [True] * 3,
                                   "gravity": [0, 0, 0]},
         "time": {"end": 1e9, "dt": 1.0, "characteristic_velocity": U},
         "fluid": {"density": 1.0, "rheology": "newtonian", "viscosity": (tau - 0.5) / 3, "collision": collision,
                   **fluid},
         "output": {"every": 1e9, "fields": ["velocity"]}}
    if les:
        d["fluid"]["les"] = {"model": "smagorinsky", "cs": les}
    return d


def warnings(run):
    return [v.message for v in run.verdicts if v.level == "warn"]


def shear_wave_rate_error(run, L, U0, nu, steps):
    """Relative error of the measured decay rate against nu k^2 (after a tenth of `steps`)."""
    k = 2 * math.pi / L
    z = run.sub.global_indices(wrapped=True)[2] + 0.5
    u = np.zeros(run.sub.ghosted_shape + (3,))
    u[..., 0] = U0 * np.sin(k * z).reshape(1, 1, -1)
    run.fluid.initialise(np.ones(run.sub.ghosted_shape), u)
    s = np.sin(k * (np.arange(L) + 0.5))

    def amp():
        return 2 * (run.fluid.moments()[1][0, 0, :, 0] * s).sum() / L

    run.run(max(10, steps // 10))
    a0 = amp()
    run.run(steps)
    return math.log(a0 / amp()) / steps / (nu * k * k) - 1


def taylor_green(run, U0, L=32):
    k = 2 * math.pi / L
    ix = run.sub.global_indices(wrapped=True)
    X, Y = np.meshgrid((ix[0] + 0.5) * k, (ix[1] + 0.5) * k, indexing="ij")
    u = np.zeros(run.sub.ghosted_shape + (3,))
    u[..., 0] = (U0 * np.sin(X) * np.cos(Y))[:, :, None]
    u[..., 1] = (-U0 * np.cos(X) * np.sin(Y))[:, :, None]
    rho = np.ones(run.sub.ghosted_shape) + (3 * (-U0**2 / 4) * (np.cos(2 * X) + np.cos(2 * Y)))[:, :, None]
    run.fluid.initialise(rho, u)
    return k


def taylor_green_rate_error(run, U0, nu, t0, t1, L=32):
    k = taylor_green(run, U0, L)
    run.run(t0)
    a0 = np.sqrt((run.fluid.moments()[1] ** 2).sum())
    run.run(t1 - t0)
    a1 = np.sqrt((run.fluid.moments()[1] ** 2).sum())
    return math.log(a0 / a1) / (t1 - t0) / (2 * nu * k * k) - 1


# -- tau from 0.5 + 1e-4 to 10 ----------------------------------------------------------------

# (collision, tau, measured decay-rate error, tolerance, warning expected). L = 16 below tau 0.7
# (the 1-2% there is the lattice's k^2 dispersion at 16 cells a wavelength), 256 above (k tau small).
SHEAR = [
    ("trt", 0.5001, -0.0634, 0.08, "close to the stable limit"),
    ("trt", 0.501, -0.0070, 0.009, None),
    ("trt", 0.6, -0.0059, 0.008, None),
    ("trt", 1.0, 2.5e-5, 1e-4, None),
    ("trt", 2.0, 4.3e-4, 6e-4, None),
    ("trt", 10.0, 0.0164, 0.021, None),
    ("bgk", 0.501, 0.0135, 0.017, "close to the stable limit"),
    ("bgk", 0.6, 0.0124, 0.016, None),
    ("bgk", 1.0, 0.0, 1e-4, None),
    ("bgk", 5.0, -0.0040, 0.0053, "bounce-back wall position depends on tau"),
    ("bgk", 10.0, -0.0201, 0.026, "bounce-back wall position depends on tau"),
]


@pytest.mark.parametrize("collision, tau, measured, tol, warning", SHEAR)
def test_shear_wave_decays_at_the_viscous_rate_from_tau_near_half_to_10(collision, tau, measured, tol, warning):
    L = 16 if tau < 0.7 else 256
    nu, U0 = (tau - 0.5) / 3, 1e-3
    run = Run(scene_from_dict(periodic_box((1, 1, L), tau, collision, U0)), COMM, None, progress=False)
    assert (warning is None) == (not warnings(run)), warnings(run)
    if warning:
        assert any(warning in w for w in warnings(run)), warnings(run)
    steps = int(min(20000, max(200, 0.5 / (nu * (2 * math.pi / L) ** 2))))
    err = shear_wave_rate_error(run, L, U0, nu, steps)
    assert abs(err) < tol, err


def test_bgk_below_its_limit_is_refused_before_the_run():
    d = periodic_box((1, 1, 16), 0.5001, "bgk", 1e-3)
    with pytest.raises(StabilityError, match=r'tau = 0.5001 is below the stable limit 0.5 \+ 1e-3 for BGK: .*'
                                             r'or use collision = "trt"'):
        Run(scene_from_dict(d), COMM, None, progress=False)


def test_taylor_green_near_tau_half_trt_stops_with_a_diagnosis_bgk_runs_inaccurate():
    """Gradients and u = 0.1 at tau = 0.5005 (cell Reynolds number 600): TRT (Lambda = 3/16)
    blows up and the run stops within the 100 steps between checks, naming the step, cell and
    values; `check` warns of the cell Reynolds number. BGK is refused at that tau; at 0.501
    (Re_cell 300) it runs, with the decay rate 15% off (measured -14.8%)."""
    d = periodic_box((32, 32, 2), 0.5005, "trt", 0.1)
    scene = scene_from_dict(d)
    verdicts = assess(LatticeParams.from_scene(scene), scene)
    assert any(v.level == "warn" and "cell Reynolds number u_lattice / nu_lattice = 600" in v.message
               and "refine dx" in v.message for v in verdicts), verdicts
    run = Run(scene, COMM, None, progress=False)
    taylor_green(run, 0.1)
    with pytest.raises(InstabilityError, match=r"instability at step \d+ .*: cell \(\d+, \d+, \d+\) at .* m has "
                                               r"rho = .*, \|u\| = .* \(lattice; limit 0.4\)") as exc:
        run.run(3000)
    step = int(str(exc.value).split("step ")[1].split()[0])
    assert step <= 600, exc.value  # measured: step 400
    bgk = Run(scene_from_dict(periodic_box((32, 32, 2), 0.501, "bgk", 0.1)), COMM, None, progress=False)
    assert any("cell Reynolds number" in w for w in warnings(bgk))
    err = taylor_green_rate_error(bgk, 0.1, 0.001 / 3, 100, 3000)
    assert -0.19 < err < -0.11, err


def test_smagorinsky_at_tau_extremes_is_clipped_and_stable():
    """LES (cs = 0.1) clips the local tau to [tau_min, tau_max] (defaults 0.505 and 5), and
    check says so: tau0 = 0.5001 runs at 0.505 (the Taylor-Green vortex decays at nu(0.505),
    measured +0.4%), tau0 = 10 at 5 (the shear wave at nu(5), +0.4%). Admitted by tau_min =
    0.5001, the vortex at cell Reynolds number 600 stays stable through 2000 steps (plain TRT
    blows up at step 400-800), the eddy viscosity keeping tau in 0.5001-0.5011; admitted by
    tau_max = 12, the shear wave decays at nu(10) (+1.9%)."""
    run = Run(scene_from_dict(periodic_box((32, 32, 2), 0.5001, "trt", 0.02, les=0.1)), COMM, None, progress=False)
    assert any("clipped, so the fluid runs at fluid.tau_min" in w for w in warnings(run)), warnings(run)
    err = taylor_green_rate_error(run, 0.02, 0.005 / 3, 100, 2000)
    assert abs(err) < 0.006, err
    run = Run(scene_from_dict(periodic_box((32, 32, 2), 0.5001, "trt", 0.02, les=0.1, tau_min=0.5001)), COMM, None,
              progress=False)
    assert not any("clipped" in w for w in warnings(run))
    taylor_green_rate_error(run, 0.02, 1e-4 / 3, 100, 2000)  # no InstabilityError
    assert np.isfinite(run.fluid.moments()[1]).all()
    assert 0.5001 <= run.fluid.tau_field.min() and run.fluid.tau_field.max() < 0.502
    run = Run(scene_from_dict(periodic_box((1, 1, 256), 10.0, "trt", 1e-3, les=0.1)), COMM, None, progress=False)
    assert any("clipped, so the fluid runs at fluid.tau_max" in w for w in warnings(run)), warnings(run)
    err = shear_wave_rate_error(run, 256, 1e-3, 4.5 / 3, 500)
    assert abs(err) < 0.006, err
    run = Run(scene_from_dict(periodic_box((1, 1, 256), 10.0, "trt", 1e-3, les=0.1, tau_max=12.0)), COMM, None,
              progress=False)
    err = shear_wave_rate_error(run, 256, 1e-3, 9.5 / 3, 500)
    assert abs(err) < 0.025, err


# -- lattice Mach up to 0.3 ---------------------------------------------------------------------

# (collision, Mach, measured decay-rate error, tolerance) on the Taylor-Green vortex at tau = 0.6
MACH = [("trt", 0.05, -1.5e-3, 2.5e-3), ("trt", 0.1, 5.1e-4, 2.5e-3), ("trt", 0.2, 8.0e-3, 0.011),
        ("trt", 0.3, 0.0199, 0.026), ("bgk", 0.3, 0.0211, 0.028)]


@pytest.mark.parametrize("collision, mach, measured, tol", MACH)
def test_taylor_green_is_accurate_up_to_mach_0_3(collision, mach, measured, tol):
    U0 = mach / math.sqrt(3)
    run = Run(scene_from_dict(periodic_box((32, 32, 2), 0.6, collision, U0)), COMM, None, progress=False)
    assert bool([w for w in warnings(run) if "lattice Mach" in w]) == (mach > 0.2 + 1e-9)
    err = taylor_green_rate_error(run, U0, 0.1 / 3, 50, 322)
    assert abs(err) < tol, err


def test_mach_above_the_limit_is_refused_and_a_hidden_runaway_stops_at_once():
    with pytest.raises(StabilityError, match=r"lattice Mach 0.398 exceeds the limit 0.35 .*lower time.dt"):
        Run(scene_from_dict(periodic_box((32, 32, 2), 0.6, "trt", 0.23)), COMM, None, progress=False)
    # the same flow at u = 0.45 with the characteristic velocity understated (0.05): the check
    # passes, and the run stops at the first check (step 100) on the runaway speed
    run = Run(scene_from_dict(periodic_box((32, 32, 2), 0.6, "trt", 0.05)), COMM, None, progress=False)
    taylor_green(run, 0.45)
    with pytest.raises(InstabilityError, match=r"instability at step 100 .*limit 0.4"):
        run.run(1000)


# -- Bingham: most of the channel a plug --------------------------------------------------------

@pytest.mark.parametrize("tau_max, low, high", [(5.0, 0.55, 0.70), (500.0, 0.0, 0.034)])
def test_bingham_channel_mostly_plug(tau_max, low, high):
    """Plug half-width 3/4 of the half-channel (75% of the cells unyielded): the plug is a
    fluid of nu = (tau_max - 1/2)/3, so its velocity excess is about (nu_p / nu_max) (y0 /
    (h - y0))^2 of the plug speed. Stable either way; with the default tau_max = 5 the profile
    is 63% off the analytic Bingham profile (REFERENCES; series.csv reports tau_clipped_fraction
    0.83 and the run warns at its first series row), with tau_max = 500 it is within 2.6%
    (measured) and the run does not warn."""
    y0_frac = 0.75
    H, nu_p, G = 24, 0.1, 3.5e-5
    h = H / 2
    y0 = y0_frac * h
    tau_y = G * y0
    d = channel(H=H, tau=0.8, g_lat=G)
    d["fluid"] = {"density": 1000.0, "collision": "trt", "rheology": "bingham",
                  "plastic_viscosity": 1000.0 * nu_p * 1e-6 / 1e-3, "yield_stress": tau_y * 1000.0,
                  "tau_max": tau_max}
    run = Run(scene_from_dict(d), COMM, None, progress=False)
    run.run(5000)
    u = run.fluid.moments()[1][0, 0, :, 0]
    assert np.isfinite(u).all()
    y = np.arange(H) + 0.5 - h
    ay = np.abs(y)
    exact = np.where(ay >= y0, G * (h * h - y * y) / (2 * nu_p) - tau_y * (h - ay) / nu_p, G * (h - y0) ** 2 / (2 * nu_p))
    err = np.abs(u - exact).max() / exact.max()
    assert low <= err < high, err
    assert run.clipped_fraction() >= 0.75
    run.diagnostics()  # a series row: the run warns when the plug is too soft to be accurate
    warned = run.fluid_phase.clipping_warning
    assert (warned is not None) == (tau_max < 100), warned
    if warned:
        assert "raise fluid.tau_max" in warned


# -- DEM stiffness over three decades ---------------------------------------------------------

@pytest.mark.parametrize("young", [1e6, 1e7, 1e8, 1e9])
def test_dem_impact_over_three_decades_of_stiffness(young):
    """Head-on impact of two spheres (restitution 0.5, 1 m/s): the automatic DEM step (1/30 of
    the Hertz contact time at the characteristic speed) follows the stiffness, so the restitution
    (within 1% of 0.5) and the contact time (1.104 times the elastic Hertz time, within 1%) do
    not change from E = 1e6 to 1e9 Pa."""
    from parlbm import contacts as C
    from parlbm.dem import DT_FRACTION, Granular
    from test_dem import R, collide
    from test_dem_scenes import material, scene

    v = 1.0
    parts = [{"position": [0.04, 0.05, 0.05], "diameter": 2 * R, "material": "grain", "velocity": [v / 2, 0, 0]},
             {"position": [0.06 + 1e-4, 0.05, 0.05], "diameter": 2 * R, "material": "grain",
              "velocity": [-v / 2, 0, 0]}]
    g = Granular(scene(materials=[material(young=young, restitution=0.5)], particles=parts, cv=v), None)
    tc = C.hertz_time(g.store.m[0] / 2, R / 2, g.materials.estar[0, 0], v)
    assert g.dt == pytest.approx(DT_FRACTION * tc, rel=1e-9)
    _, dur, vafter = collide(g)
    assert -vafter / v == pytest.approx(0.5, rel=0.01)  # measured 0.498-0.503
    assert dur / tc == pytest.approx(1.104, rel=0.01)  # the damped contact lasts 10.4% longer, at every E
    assert np.isfinite(g.store.x[:2]).all()


# -- a free surface falling fast enough to cross a cell per step -------------------------------

def test_free_fall_of_a_cell_per_step_is_refused_or_stops_with_a_diagnosis():
    """Free fall over the domain height H reaches u = sqrt(2 g H); with 3 g_lattice H < 0.2 (the
    hydrostatic limit) that is u_lattice < sqrt(0.4 / 3) = 0.37: a fall of a cell per step
    within a closed domain is always refused before the run. Along a periodic axis the fall has
    no end: check warns, and the run stops on the runaway speed (|u| > 0.4) with the cell."""
    def drop(periodic, dt=None, end=0.5):
        d = {"name": "drop", "domain": {"size": [0.016, 0.004, 0.016], "dx": 0.001,
                                        "periodic": [True, True, periodic], "gravity": [0, 0, -9.81]},
             "time": {"end": end},
             "fluid": {"density": 1000.0, "viscosity": 0.05, "collision": "trt",
                       "fill": [{"shape": "box", "min": [0.006, 0, 0.006], "max": [0.010, 0.004, 0.010]}]},
             "output": {"every": 1.0, "fields": ["fill"]}}
        if dt:
            d["time"]["dt"] = dt
        return scene_from_dict(d)

    # closed along gravity, dt = 2 ms: sqrt(2 g H) = 0.56 m/s is 1.12 cells per step
    with pytest.raises(StabilityError, match=r"lattice Mach 1.94 exceeds the limit 0.35 .*lower time.dt"):
        Run(drop(False, dt=2e-3), COMM, None, progress=False)
    scene = drop(False, dt=2e-3)
    errors = [v.message for v in assess(LatticeParams.from_scene(scene), scene) if v.level == "error"]
    assert any("hydrostatic density variation 3 |g_lattice| H = 1.88 exceeds the limit 0.2" in m for m in errors)
    # periodic along gravity: the drop accelerates without bound (g_lattice = 3.1e-4 per step)
    run = Run(drop(True), COMM, None, progress=False)
    assert any("gravity along a periodic axis" in w and "Mach 1.52" in w for w in warnings(run)), warnings(run)
    with pytest.raises(InstabilityError, match=r"instability at step (8|9|10)00 .*\|u\| = 0.4\d+ \(lattice; limit 0.4\)"):
        run.run()
    assert run.sim.step <= 1000  # measured: stopped at step 900 (free fall alone reaches 0.4 at step 1280)


# -- coupled particles: density ratio 0.5 to 10, 3 to 30 cells across ------------------------

def _coupled_sphere(ratio, d, steps):
    """A sphere of density ratio x the liquid's and d cells across, at rest in the middle of
    the closed tank of jobs/scenes/settling_sphere.toml (1 mm cells, tau 0.74; the tank 3 d
    wide and 4 d tall, at least 12 x 12 x 16 cells), released: its vertical speed every 10 steps
    (m/s), the run, and the inviscid start a = g (ratio - 1) / (ratio + 1/2) (buoyancy and
    added mass; the viscous and history forces take over later)."""
    from parlbm.scene import load_scene

    rho_f, dx = 1260.0, 0.001
    D = d * dx
    L, H = max(3 * D, 0.012), max(4 * D, 0.016)
    sets = [f"domain.size=[{L}, {L}, {H}]", f"particles.material[0].density={ratio * rho_f}",
            f"particles.particle[0].diameter={D}", f"particles.particle[0].position=[{L / 2}, {L / 2}, {H / 2}]",
            "time.end=1.0"]
    run = Run(load_scene(os.path.join(REPO, "jobs", "scenes", "settling_sphere.toml"), sets), COMM, None,
              progress=False)
    vz = []
    for _ in range(steps // 10):
        run.run(10)
        vz.append(float(run.granular.store.v[0, 2]))
    a = 9.81 * (ratio - 1) / (ratio + 0.5)
    return np.array(vz), run, a


@pytest.mark.parametrize("ratio, low, high", [(0.5, 0.55, 0.65), (10.0, 0.91, 0.98)])
def test_coupled_sphere_density_ratio_half_to_ten(ratio, low, high):
    """A light sphere (0.5 of the liquid's density) rises, a heavy one (10) sinks, both stable;
    their speed after 20 steps (2 ms) against the inviscid start a t: 0.598 of it for the
    light one (the history force weighs most when the added mass dominates), 0.944 for the
    heavy one (measured, d = 12 cells)."""
    vz, run, a = _coupled_sphere(ratio, 12, 200)
    assert np.isfinite(vz).all() and np.sign(vz[-1]) == -np.sign(a)
    frac = vz[1] / (-a * 20 * run.sim.dt)
    assert low < frac < high, frac
    assert run.diagnostics()["max_velocity"] < 0.2  # m/s: the liquid stays slow (lattice u < 0.02)


def test_coupled_sphere_3_to_30_cells_across():
    """Twice the liquid's density. 30 cells across: after 20 steps it moves at 0.978 of the
    inviscid start (viscous forces are slow on a large sphere; measured). 3 cells across: stable,
    but under-resolved: it settles at 1.27 times the Stokes speed in a tank 4 diameters wide,
    where the walls should slow it below it; `check` warns below 6 cells across."""
    from parlbm.scene import load_scene

    vz, run, a = _coupled_sphere(2.0, 30, 30)
    frac = vz[1] / (-a * 20 * run.sim.dt)
    assert np.isfinite(vz).all() and 0.95 < frac < 1.0, frac
    vz, run, a = _coupled_sphere(2.0, 3, 200)
    stokes = 2 / 9 * 1260.0 * 9.81 * 0.0015 ** 2 / 1.0
    assert np.isfinite(vz).all() and 1.2 < -vz[-1] / stokes < 1.35, -vz[-1] / stokes
    sc = load_scene(os.path.join(REPO, "jobs", "scenes", "settling_sphere.toml"), ["particles.particle[0].diameter=0.003"])
    warned = [v.message for v in assess(LatticeParams.from_scene(sc), sc) if v.key == "particles"]
    assert warned and "under-resolved" in warned[0]


def test_the_check_kernel_finds_the_cell_the_moments_give():
    """The stability check reads the populations without storing the moments
    (kernels.boundary.runaway_cells): on a dam break with a NaN, a fast fluid cell and a
    fast interface cell planted in it, it reports the same first cell (C order of (i, j, k))
    and values as the check on the stored moments, and nothing on the clean state."""
    from parlbm.scene import load_scene

    run = Run(load_scene(os.path.join(REPO, "tests", "scenes", "dambreak_small.toml")), COMM, None, progress=False)
    run.run(30)
    ph = run.fluid_phase
    assert ph._runaway_cell() is None and ph._runaway_cell_of(*run.fluid.moments()) is None
    fl = run.fluid
    f = fl.copy(fl.parity)
    flag = fl.flag
    fluid = np.argwhere(flag[1:-1, 1:-1, 1:-1] == 1) + 1
    iface = np.argwhere(flag[1:-1, 1:-1, 1:-1] == 2) + 1
    picks = [tuple(fluid[len(fluid) // 2]), tuple(fluid[-1]), tuple(iface[len(iface) // 3])]
    for n, (i, j, k) in enumerate(reversed(picks)):  # a NaN, then two fast cells (x momentum)
        f[1, i, j, k] = np.nan if n == 0 else 0.5 * n
        f[1, i - 1, j, k] = np.nan if n == 0 else 0.5 * n
        want = ph._runaway_cell_of(*run.fluid.moments())
        got = ph._runaway_cell()
        assert want is not None and got[0] == want[0]
        assert np.array_equal(np.array(got[1:]), np.array(want[1:]), equal_nan=True)
