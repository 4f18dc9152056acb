"""Free surface by mass tracking: exact mass, rest state, decomposition invariance."""
import csv
import os

import h5py
import numpy as np
import pytest
from mpi4py import MPI

from fluidcases import BUOYANCY_N, buoyancy_tank
from mpirun import REPO, run_cli
from parlbm.freesurface import RHO_GAS
from parlbm.runner import Run
from parlbm.scene import load_scene, scene_from_dict

DAM = os.path.join(REPO, "tests", "scenes", "dambreak_small.toml")


def tank(viscosity=3.0, level=0.0205):
    return {"name": "tank",
            "domain": {"size": [0.02, 0.004, 0.04], "dx": 0.001, "periodic": [False, True, False],
                       "gravity": [0, 0, -9.81]},
            "time": {"end": 1.0, "dt": 1e-4},
            "fluid": {"density": 1000.0, "rheology": "newtonian", "viscosity": viscosity, "collision": "trt",
                      "fill": [{"shape": "box", "min": [0, 0, 0], "max": [0.02, 0.004, level]}]},
            "output": {"every": 1.0, "fields": ["fill"]}}


@pytest.mark.parametrize("level", [0.0205, 0.0208, 0.0202])
def test_tank_at_rest_is_hydrostatic(level):
    """Tank filled to 20.5, 20.8 and 20.2 cells: |u| < 1e-6 (lattice) after 2000 steps, mass
    constant to 1e-12, and the pressure p - p_gas = rho g (surface - z) within 1% in every
    liquid cell, with the surface where the fill puts it (interface cell + its fill): the gas
    pressure acts at the surface, not half a cell above whichever cell holds it (there the
    top cells would be off by 20%)."""
    run = Run(scene_from_dict(tank(level=level)), MPI.COMM_SELF, None, progress=False)
    assert run.fs is not None
    m0 = run.liquid_mass()
    run.run(2000)
    rho, u = run.fluid.moments()
    assert np.abs(u).max() < 1e-6
    assert abs(run.liquid_mass() / m0 - 1) < 1e-12
    col = rho[10, 1, :]
    fill = run.fill()[10, 1, :]
    top = int(np.flatnonzero(fill > 0)[-1])  # the interface cell
    surface = top + fill[top]  # liquid height in cells
    z = np.arange(top) + 0.5
    p = (col[:top] - RHO_GAS) / 3  # lattice pressure relative to the gas
    g = 9.81 * 1e-8 / 1e-3
    exact = col[:top] * g * (surface - z)
    assert np.abs(p / exact - 1).max() < 0.01
    # the liquid's density settles to the gas pressure at the surface (weak compressibility),
    # which moves the level by up to 0.05 cells (measured)
    assert abs(surface - level / 0.001) < 0.07


def test_full_scene_is_not_free_surface():
    d = tank(level=0.04)
    run = Run(scene_from_dict(d), MPI.COMM_SELF, None, progress=False)
    assert run.fs is None


def read(out, step):
    with h5py.File(os.path.join(out, "snapshots", f"{step:08d}.h5"), "r") as f:
        return {k: f["fields"][k][()] for k in f["fields"]}


# The closed box, and the same box with free-slip side walls (the front runs along them; their
# links reach into the neighbour rank's ghost cells).
VARIANTS = {"closed": [], "free_slip_sides": ["--set", "domain.periodic=[false,false,false]",
                                              "--set", "boundary.y_min=free_slip", "--set", "boundary.y_max=free_slip"]}


@pytest.fixture(scope="module", params=list(VARIANTS))
def dam_runs(tmp_path_factory, request):
    outs = {}
    for n in (1, 2, 3):
        out = str(tmp_path_factory.mktemp(f"dam{request.param}{n}"))
        run_cli(["run", DAM, "--out", out, "--quiet", "--set", "output.series_every=0.005", *VARIANTS[request.param]],
                ranks=n, timeout=600)
        outs[n] = out
    return outs


def test_dam_break_mass_exact(dam_runs):
    for n, out in dam_runs.items():
        with open(os.path.join(out, "series.csv")) as fh:
            rows = list(csv.DictReader(fh))
        assert int(rows[-1]["step"]) == 2000
        m = np.array([float(r["fluid_mass"]) for r in rows])
        assert np.abs(m / m[0] - 1).max() < 1e-12, (n, np.abs(m / m[0] - 1).max())
        front = [float(r["front_position_x"]) for r in rows]
        assert front[-1] > 0.04  # the surge ran past the bump


def series(out):
    with open(os.path.join(out, "series.csv")) as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize("n", [2, 3])
def test_dam_break_bit_identical(dam_runs, n):
    """Snapshots, and the series' sums (mass, energy, the force on the bump), to the bit."""
    for step in (1000, 2000):
        ref, got = read(dam_runs[1], step), read(dam_runs[n], step)
        for name in ref:
            assert np.array_equal(ref[name], got[name]), (name, step, n)
    assert (read(dam_runs[1], 2000)["flag"] == 2).sum() > 50  # there is a free surface
    ref, got = series(dam_runs[1]), series(dam_runs[n])
    cols = ["fluid_mass", "kinetic_energy", "max_velocity", "front_position_x"]
    cols += [c for c in ref[0] if c.startswith("obstacle.")]
    assert len(cols) == 7 and len(ref) == len(got)
    for a, b in zip(ref, got):
        assert [a[c] for c in cols] == [b[c] for c in cols], (n, a["step"])
    assert max(abs(float(r["obstacle.bump.force_x"])) for r in ref) > 0  # the surge hits the bump


def block(half):
    """A liquid block collapsing under gravity, periodic in y: the whole tank (60 x 30 cells,
    the block in the middle) or its right half with a free-slip symmetry plane at x_min."""
    lx = 0.03 if half else 0.06
    x0 = 0.0 if half else 0.03
    return {"name": "block",
            "domain": {"size": [lx, 0.004, 0.03], "dx": 0.001, "periodic": [False, True, False],
                       "gravity": [0, 0, -9.81]},
            "time": {"end": 1.0, "dt": 1e-4},
            "fluid": {"density": 1000.0, "rheology": "newtonian", "viscosity": 0.05, "collision": "trt",
                      "fill": [{"shape": "box", "min": [max(x0 - 0.008, 0.0), 0, 0], "max": [x0 + 0.008, 0.004, 0.02]}]},
            "boundary": {"x_min": "free_slip" if half else "no_slip"},
            "output": {"every": 1.0, "fields": ["fill"]}}


def test_free_slip_symmetry_plane_equals_the_mirrored_full_tank():
    """A free-slip wall is a mirror plane: the half tank follows the right half of the full
    one, and its mass stays exact (1e-12). Populations and masses are the mirror images to
    round-off until the first conversion at the plane (step ~150); then the excess-mass shares
    differ (the full tank also hands them across the plane): measured, fill within 8e-4 over
    600 steps of collapse (the column at the plane falls by 10 cells). Before interface cells
    booked the mass reflected along a free-slip wall and reconstructed its gas-side links,
    the fill differed by 0.69 after 600 steps and the half tank gained mass (1e-7 per 1000
    steps): the liquid piled up at the plane."""
    full = Run(scene_from_dict(block(False)), MPI.COMM_SELF, None, progress=False)
    half = Run(scene_from_dict(block(True)), MPI.COMM_SELF, None, progress=False)
    m0 = half.liquid_mass()
    full.run(100)
    half.run(100)
    assert np.abs(full.fill()[30:] - half.fill()).max() < 1e-13
    full.run(500)
    half.run(500)
    a, b = full.fill()[30:], half.fill()
    assert np.abs(a - b).max() < 2e-3, np.abs(a - b).max()
    assert abs(half.liquid_mass() / m0 - 1) < 1e-12
    assert b[0].sum(axis=1).mean() < 10.0  # the column at the plane came down from 20 cells


@pytest.mark.parametrize("m, reverted", [(0.1, True), (1.01, False)])
def test_enclosed_cell_that_fills_without_receivers(m, reverted):
    """An interface cell that fills (no gas neighbour) with nobody to take its excess or
    deficit: a deficit (a gas pocket closing at low fill) leaves it interface as it is; an
    excess is kept by scaling its populations to rho = m. Before, a deficit was scaled in
    too: a pocket closing at 0.1 fill made rho = 0.4 and blew the 3-D dam break up."""
    import parlbm.kernels.freesurface as kf
    from parlbm.lattice import W
    shape = np.array([5, 5, 5])
    G = int(shape.prod())
    F = np.tile(np.asarray(W, dtype=np.float64)[:, None], (1, G)).ravel()  # rest, rho = 1
    flag = np.full(G, kf.FLUID, dtype=np.uint8)
    x = 2 + 5 * (2 + 5 * 2)
    flag[x] = kf.TO_FLUID
    mass = np.ones(G)
    mass[x] = m
    share = np.zeros(G)
    band = np.array([x], dtype=np.int64)
    before = F.copy()
    kf.excess_shares(F, 0, G, shape, band, flag, mass, share)
    cell = F.reshape(19, G)[:, x]
    if reverted:
        assert flag[x] == kf.REVERTED and np.array_equal(F, before)
    else:
        assert flag[x] == kf.TO_FLUID and abs(cell.sum() - m) < 1e-14
    assert share[x] == 0.0


def test_3d_dam_break_runs_through_the_impact():
    """The benchmark's 3-D dam break (128 x 32 x 64 closed tank, tau = 0.506) for 3000 steps:
    the surge hits the far wall and gas pockets close behind it. It blew up at step 900
    (pockets closing at low fill were scaled to rho = m); now it stays stable (Run raises
    InstabilityError otherwise) with |u| < 0.3 (lattice; measured 0.23) and exact mass."""
    from parlbm.bench import _dambreak3d_scene
    run = Run(_dambreak3d_scene(128, "float64"), MPI.COMM_SELF, None, progress=False)
    m0 = run.liquid_mass()
    umax = 0.0
    for _ in range(30):
        run.run(100)
        umax = max(umax, float(np.abs(run.fluid.moments()[1]).max()))
    assert umax < 0.3
    assert abs(run.liquid_mass() / m0 - 1) < 1e-12


def test_obstacle_crossing_the_surface_feels_its_buoyancy():
    """series.csv's obstacle force in a free-surface run is the flow's, relative to the gas
    pressure: a cube half immersed in water at rest feels rho g V_submerged upwards within 1%
    (measured 0.09% after 1000 steps; the absolute lattice pressure on its wet faces alone
    gave 599 times that), nothing sideways. The gas cells' populations carry no force: filled
    with anything, the force keeps its bits."""
    run = Run(scene_from_dict(buoyancy_tank()), MPI.COMM_SELF, None, progress=False)
    assert run.fs is not None
    run.run(1000)
    row = run.diagnostics()
    assert abs(row["obstacle.block.force_z"] / BUOYANCY_N - 1) < 0.01, row["obstacle.block.force_z"]
    assert abs(row["obstacle.block.force_x"]) < 1e-9 * BUOYANCY_N
    assert abs(row["obstacle.block.force_y"]) < 1e-9 * BUOYANCY_N
    fl = run.fluid
    before = fl.obstacle_forces().copy()
    gas = np.flatnonzero(fl.flag.ravel(order="F") == 0)
    assert gas.size > 1000
    for q in range(19):
        fl.F[fl.parity * 19 * fl.G + q * fl.G + gas] = 7.5
    assert np.array_equal(fl.obstacle_forces(), before)


def dam_wall(dx):
    """Water 10 mm deep held at rest by a 2 mm wall across a tank (periodic in y), dry on its
    other side; dt ~ dx^2 (the same tau at both resolutions)."""
    return {"name": "dam_wall",
            "domain": {"size": [0.024, 0.004, 0.024], "dx": dx, "periodic": [False, True, False],
                       "gravity": [0, 0, -9.81]},
            "time": {"end": 1.0, "dt": 1e-4 * (dx / 0.001) ** 2},
            "fluid": {"density": 1000.0, "rheology": "newtonian", "viscosity": 3.0, "collision": "trt",
                      "fill": [{"shape": "box", "min": [0, 0, 0], "max": [0.012, 0.004, 0.010]}]},
            "obstacle": [{"name": "dam", "shape": "box", "min": [0.012, 0.0, 0.0], "max": [0.014, 0.004, 0.020]}],
            "output": {"every": 1.0, "fields": ["fill"]}}


def test_dam_holding_water_at_rest_feels_the_hydrostatic_thrust():
    """The wall's force is rho g h^2 W / 2 along x, nothing vertical (its top is dry), to first
    order in dx / h: measured 3.24% low at h = 10 cells, 1.64% at 20. The bottom cell's
    diagonal link into the corner belongs to the floor, not the wall: p(dx/2) / 6 of the
    thrust, 3.17% at 10 cells."""
    thrust = 1000.0 * 9.81 * 0.010**2 * 0.004 / 2
    err = []
    for dx, steps in ((0.001, 800), (0.0005, 2000)):
        run = Run(scene_from_dict(dam_wall(dx)), MPI.COMM_SELF, None, progress=False)
        run.run(steps)
        row = run.diagnostics()
        err.append(row["obstacle.dam.force_x"] / thrust - 1)
        assert abs(row["obstacle.dam.force_z"]) < 1e-5 * thrust
    assert -0.04 < err[0] < 0 and -0.02 < err[1] < 0, err
    assert 1.7 < err[0] / err[1] < 2.3, err  # first order


def test_kinetic_energy_is_the_liquids():
    """series.csv's kinetic_energy is 1/2 sum m |u|^2 of the liquid: a drop (radius 6.3 cells,
    632 interface cells) moving as a whole at U gives 1/2 M U^2 with M = fluid_mass, to
    round-off. Interface cells hold fill * rho of liquid; counted at full density they gave
    1.29 times that."""
    from parlbm.boundaries import fill_fraction

    d = {"name": "drop",
         "domain": {"size": [0.024, 0.024, 0.024], "dx": 0.001, "periodic": [True, True, True],
                    "gravity": [0, 0, 0]},
         "time": {"end": 1.0, "dt": 1e-4},
         "fluid": {"density": 1000.0, "rheology": "newtonian", "viscosity": 3.0, "collision": "trt",
                   "fill": [{"shape": "sphere", "center": [0.012, 0.012, 0.012], "radius": 0.0063}]},
         "output": {"every": 1.0, "fields": ["fill"]}}
    run = Run(scene_from_dict(d), MPI.COMM_SELF, None, progress=False)
    U = 0.02  # lattice
    run.fs.initialise(fill_fraction(run.scene, run.units, run.sub), 1.0, (U, 0.0, 0.0))
    assert (run.fluid.flag == 2).sum() > 500
    row = run.diagnostics()
    u_si = U * run.units.dx / run.units.dt
    assert row["kinetic_energy"] / (0.5 * row["fluid_mass"] * u_si**2) == pytest.approx(1.0, abs=1e-12)



def test_lists_skip_dry_planes_and_change_nothing():
    """The lists skip the z planes with no liquid whose neighbours have none either
    (FreeSurface.live): a block of liquid falls through dry planes onto a shallow pool;
    each step the runs, interface cells, wetted wall cells and the rows' spans are the same
    arrays as a scan of every plane would give, while a third or more of the planes are
    skipped."""
    d = tank(viscosity=0.3)
    d["fluid"]["fill"] = [{"shape": "box", "min": [0, 0, 0], "max": [0.02, 0.004, 0.004]},
                          {"shape": "box", "min": [0.006, 0, 0.022], "max": [0.014, 0.004, 0.03]}]
    run = Run(scene_from_dict(d), MPI.COMM_SELF, None, progress=False)
    fs, links = run.fs, run.fluid.links
    z0 = None
    for step in range(400):
        run.run(1)  # the step's lists, skipping
        live = fs.live[1:-1].copy()
        assert 0 < live.sum() < 0.67 * live.size, live  # there is a dry part to skip
        if z0 is None:
            z0 = np.flatnonzero(live)[-1]
        fl = run.fluid

        def lists():
            return [a.copy() for a in (fl.run_start, fl.run_len, fs.icells, fs.lone, fs.joined, fs.ghosts,
                                       links.cells, links.row_lo, links.row_hi)]

        got = lists()
        fs.skip_dry = False
        fs.rebuild()
        fs.skip_dry = True
        ref = lists()
        for a, b in zip(got, ref):
            assert np.array_equal(a, b), step
        assert np.array_equal(fs.live[1:-1], live)
    assert np.flatnonzero(live)[-1] < z0 - 3  # the block fell through planes that were dry
