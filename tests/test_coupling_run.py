"""Coupled runs through parlbm.runner.Run (parlbm.phases.CouplingPhase), serial: what the
coupling phase does with a scene's [fluid] and [particles].

Measured (held = this step's momentum exchange over the DEM sub-steps, averaged = the mean
of this step's and the last step's; CouplingPhase.HYDRO):
- settling sphere in its tank (jobs/scenes/settling_sphere.toml, 3000 steps, mean and
  fluctuation over the last 1500): held -7.6219 mm/s, 4.39%; averaged -7.6218 mm/s, 4.39%
  (the fluctuation comes from the cells the sphere crosses: the same with the non-equilibrium
  refill, -7.6220 mm/s, or without the covered cells' momentum, -7.6194 mm/s);
- a sphere of twice the liquid's density moving at 0.015 (lattice) into a liquid at rest,
  tau 0.515: held, the force alternates in sign and grows (blown up at step 58); averaged,
  it slows down smoothly (also at tau 0.503). Hence the default "averaged".
- a neutrally buoyant sphere (d = 8) centred in a Couette flow (walls 32 cells apart, periodic
  24 x 24): rotation 0.9813 of half the shear rate (the walls at 4 diameters and the images
  at 3 diameters slow it down).
"""
import math
import os
import tempfile

import numpy as np
import pytest
from mpi4py import MPI

from parlbm import phases
from parlbm.errors import InstabilityError
from parlbm.runner import Run
from parlbm.scene import load_scene

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

MATERIAL = """
[particles]
[[particles.material]]
name = "grain"
density = {density}
young_modulus = 1.0e6
poisson_ratio = 0.3
restitution = 0.3
friction = 0.3
"""

SHEAR = """
name = "shear_rotation"
[domain]
size = [0.024, 0.024, 0.032]
dx = 0.001
periodic = [true, true, false]
gravity = [0.0, 0.0, 0.0]
[time]
end = 2.0
dt = 1.0e-3
characteristic_velocity = 0.01
[boundary]
z_min = { type = "velocity", value = [-0.01, 0.0, 0.0] }
z_max = { type = "velocity", value = [0.01, 0.0, 0.0] }
[fluid]
density = 1000.0
viscosity = 0.33333333333333333
""" + MATERIAL.format(density=1000.0) + """
[[particles.particle]]
position = [0.012, 0.012, 0.016]
diameter = 0.008
material = "grain"
"""

LAUNCH = """
name = "launch"
[domain]
size = [0.032, 0.032, 0.032]
dx = 0.001
periodic = [true, true, false]
gravity = [0.0, 0.0, 0.0]
[time]
end = 0.03
dt = 1.0e-4
characteristic_velocity = 0.2
[boundary]
z_min = "no_slip"
z_max = "no_slip"
[fluid]
density = 1000.0
viscosity = 0.05
""" + MATERIAL.format(density=2000.0) + """
[[particles.particle]]
position = [0.016, 0.016, 0.016]
velocity = [0.15, 0.0, 0.0]
diameter = 0.008
material = "grain"
"""


def scene_file(text, name):
    d = tempfile.mkdtemp(prefix="parlbm-coupling-")
    path = os.path.join(d, name + ".toml")
    with open(path, "w") as fh:
        fh.write(text)
    return path


def make(path, sets=()):
    return Run(load_scene(path, list(sets)), MPI.COMM_SELF, None, progress=False)


def test_coupled_run_parts():
    """The phase's pieces, columns and snapshot arrays; particle cells in the flag field."""
    run = make(os.path.join(REPO, "jobs", "scenes", "settling_sphere.toml"))
    names = run.timestep.names()
    assert names.index("coupling: map") < names.index("fluid: halo exchange, wall links") \
        < names.index("coupling: moving links") < names.index("coupling: force sums, lubrication")
    assert {"hydro_force_x", "hydro_force_y", "hydro_force_z"} <= set(run.series_columns())
    run.run(20)
    assert (run.fields(("flag",))["flag"] == 4).sum() > 800  # the sphere: 905 cells
    row = run.diagnostics()
    g = run.granular
    weight = g.store.m[0] * 9.81
    # buoyancy (from the pressure on the links) and the drag: upwards, less than the weight
    assert 0.8 * weight < row["hydro_force_z"] < weight
    assert row["hydro_force_z"] == pytest.approx(g.hydro_force[0, 2], rel=1e-12)  # an exact sum (fixed point)
    parts, _ = run.phases[-2].particles()
    assert {"hydro_force", "hydro_torque"} <= set(parts)


def test_shear_flow_rotation_half_the_shear_rate():
    run = make(scene_file(SHEAR, "shear_rotation")).run(1500)
    w = run.granular.store.w[0]
    half_rate = 0.01 / 0.032  # (2 U / H) / 2
    assert abs(w[1] / half_rate - 1) < 0.03, w   # measured -1.87%
    assert abs(w[0]) < 1e-6 * half_rate and abs(w[2]) < 1e-6 * half_rate


def launch_speeds(mode, steps):
    old = phases.CouplingPhase.HYDRO
    phases.CouplingPhase.HYDRO = mode
    try:
        run = make(scene_file(LAUNCH, "launch"))
        v = []
        for _ in range(steps):
            run.run(1)
            v.append(run.granular.store.v[0, 0])
        return np.array(v)
    finally:
        phases.CouplingPhase.HYDRO = old


def test_averaged_force_is_stable_at_low_viscosity():
    v = launch_speeds("averaged", 200)
    assert np.all(np.isfinite(v)) and 0.05 < v[-1] < 0.15
    assert np.all(np.abs(np.diff(v[20:])) < 0.01)  # no alternating force
    with pytest.raises(InstabilityError):
        launch_speeds("held", 200)


def test_sphere_settling_onto_the_floor_with_lubrication():
    """A sphere (d = 8) settling onto the floor of its tank (10 g, Re 0.06): it slows down in the
    last cell of the gap (the lattice resolves the film down to about a cell, the lubrication
    correction below 2/3 of a cell, its coefficient capped at half the sphere's mass per step
    below a gap of about 0.1 cell) and comes to rest on the floor without a rebound, its
    overlap that of the contact under the sphere's weight (the DEM's softened Hertz law).
    Measured: 8.7 mm/s at a gap of 0.8 cell, 4.0 at 0.2, lands at 3.9 mm/s, rests at an
    overlap of 0.037 cell. Without the correction: 13 mm/s at 0.27 cell, a rebound, the
    deepest overlap 0.040 cell."""
    sets = ['particles.particle=[{position=[0.012, 0.012, 0.005], diameter=0.008, material="sphere"}]',
            "domain.size=[0.024, 0.024, 0.024]", "domain.gravity=[0.0, 0.0, -98.1]",
            "time.characteristic_velocity=0.1"]
    run = make(os.path.join(REPO, "jobs", "scenes", "settling_sphere.toml"), sets)
    g = run.granular
    gap, v = [], []
    for _ in range(2000):
        run.run(1)
        gap.append(g.store.x[0, 2] / 1e-3 - 4.0)  # cells
        v.append(g.store.v[0, 2] * 1e3)  # mm/s
    gap, v = np.array(gap), np.array(v)
    far = v[(gap > 0.7) & (gap < 0.9)].mean()
    near = v[(gap > 0.15) & (gap < 0.25)].mean()
    assert far < -5.0 and near > 0.65 * far, (far, near)  # slower near the floor (measured 0.47)
    rest = gap[-1]
    assert -0.05 < rest < 0.0 and abs(v[-1]) < 0.01  # mm/s: at rest
    assert gap.min() > rest - 1e-4  # no overshoot beyond the resting overlap
    assert v.max() < 1e-3  # no rebound


def hindered_settling_speed(c, d=0.008, drho=500.0, mu=1.0):
    """Mean settling speed (m/s) of a random suspension of spheres (8 cells across, 1500 kg/m^3
    in a 1 Pa s liquid of 1000 kg/m^3: Stokes speed 17.4 mm/s, Re 0.14) at solid fraction c in
    the upper part of a tank 32 x 32 x 128 cells (periodic sideways, walls below and above:
    the liquid's return flow keeps the volume flux zero), steps 1500-3000."""
    from parlbm.scene import scene_from_dict

    n = int(round(c * 0.032 * 0.032 * 0.08 / (math.pi / 6 * d ** 3)))
    sc = {"name": "hindered", "time": {"end": 1.0, "dt": 1e-4},
          "domain": {"size": [0.032, 0.032, 0.128], "dx": 0.001, "periodic": [True, True, False],
                     "gravity": [0.0, 0.0, -9.81]},
          "boundary": {"z_min": "no_slip", "z_max": "no_slip"},
          "fluid": {"density": 1000.0, "viscosity": mu, "collision": "trt"},
          "particles": {"material": [{"name": "g", "density": 1000.0 + drho, "young_modulus": 1e6,
                                      "poisson_ratio": 0.3, "restitution": 0.3, "friction": 0.3}],
                        "group": [{"material": "g", "shape": "sphere", "diameter": d, "count": n,
                                   "region": {"shape": "box", "min": [0, 0, 0.04], "max": [0.032, 0.032, 0.12]},
                                   "placement": "random", "seed": 3}]},
          "output": {"fields": ["flag"]}}
    run = Run(scene_from_dict(sc), MPI.COMM_SELF, None, progress=False).run(1500)
    v = []
    for _ in range(15):
        run.run(100)
        s = run.granular.store
        v.append(-s.v[:s.n, 2].mean())
    return float(np.mean(v))


@pytest.mark.slow
def test_richardson_zaki_exponent():
    """Hindered settling of a random suspension at four solid fractions follows (1 - c)^n:
    the slope of ln v against ln(1 - c) is n = 4.46 (measured; Richardson & Zaki 1954: 4.65 at
    low Re). v / U_St = 0.600, 0.472, 0.343, 0.285 at c = 0.05, 0.10, 0.15, 0.20; the fit's
    v(c -> 0) is 0.75 U_St (the tank's walls and the periodic images slow a lone sphere).
    About 2 minutes on one core: `make test-slow`."""
    cs = np.array([0.05, 0.10, 0.15, 0.20])
    v = np.array([hindered_settling_speed(c) for c in cs])
    n, a = np.polyfit(np.log(1 - cs), np.log(v), 1)
    u_st = 2 / 9 * 500.0 * 9.81 * 0.004 ** 2 / 1.0
    assert abs(n - 4.46) < 0.3, (n, v / u_st)
    assert abs(math.exp(a) / u_st - 0.75) < 0.05


def test_kernel_periodic_images_with_particles_equal_the_halo_copies():
    """A coupled run on one block lets the stream-collide kernels write the periodic images
    (Fluid.kernel_wrap) and the refill those of the cells it refills
    (kernels.coupling.wrap_images): the same bits as the halo exchange's copies after 150
    steps of a sphere launched along the periodic seam (covering and uncovering cells on
    the first and last layers of x and y), in its trajectory, forces and fluid."""
    from parlbm.fluid import NO_WRAP

    path = scene_file(LAUNCH, "launch")
    sets = ["particles.particle[0].position=[0.029, 0.0305, 0.016]", "particles.particle[0].velocity=[0.15, 0.1, 0.0]"]
    runs = []
    for wrap in (True, False):
        run = make(path, sets)
        assert list(run.fluid.wrap[:3]) == [1, 1, 0]
        if not wrap:
            run.fluid.wrap = NO_WRAP
        run.run(150)
        runs.append(run)
    a, b = runs
    ga, gb = (next(ph for ph in r.phases if ph.name == "granular").granular.store for r in runs)
    assert np.array_equal(ga.x[:ga.n], gb.x[:gb.n]) and np.array_equal(ga.v[:ga.n], gb.v[:gb.n])
    assert ga.x[0, 0] - 0.029 > 0.001 and ga.x[0, 0] + 0.004 > 0.032  # it moved, on the seam
    ca, cb = (next(ph for ph in r.phases if ph.name == "coupling").cp for r in runs)
    assert ca.book_uncovered != 0.0  # cells were refilled
    fa, fb = a.fluid, b.fluid
    assert np.array_equal(fa.flag, fb.flag)
    rho_a, u_a = fa.moments()
    rho_b, u_b = fb.moments()
    assert np.array_equal(rho_a, rho_b) and np.array_equal(u_a, u_b)
