"""Particles in a free-surface flow (parlbm.phases.CouplingPhase on a FreeSurfacePhase).

- The floating sphere (jobs/scenes/floating_sphere.toml: density 0.5 of the liquid, 12 cells
  across, dropped from 3 mm above the pool) comes to rest floating half immersed: its centre
  within a cell of the surface far from it (measured: 0.02 cells after 0.3 s), at rest, with
  the hydrodynamic force carrying its weight (measured 0.05% off). Buoyancy comes from the
  pressure on the wetted links only, relative to the gas pressure.
- The cell kinds of a coupled free-surface run: a cell a particle uncovers in the air stays
  gas, in the liquid it becomes fluid, at the surface interface; a fluid cell never touches
  gas; the covered cells hold no tracked mass or fill.
- The mass budget of 50 grains falling into a Bingham pool closes to round-off on one rank.
"""
import os

import numpy as np
from mpi4py import MPI

from parlbm.flags import FLUID, GAS, INTERFACE, PARTICLE
from parlbm.lattice import C
from parlbm.runner import Run
from parlbm.scene import load_scene

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FLOAT = os.path.join(REPO, "jobs", "scenes", "floating_sphere.toml")


def make(path, sets=()):
    return Run(load_scene(path, list(sets)), MPI.COMM_SELF, None, progress=False)


def surface_height(run, margin=3):
    """The liquid height (m) of the columns within `margin` cells of the side walls."""
    col = run.fields(("fill",))["fill"].sum(axis=2) * run.units.dx
    far = np.zeros(col.shape, bool)
    far[:margin, :] = far[-margin:, :] = far[:, :margin] = far[:, -margin:] = True
    return float(col[far].mean())


def fluid_touches_gas(flag):
    gas = flag == GAS
    bad = 0
    for c in C[1:]:
        bad += int(((flag == FLUID) & np.roll(gas, tuple(-c), (0, 1, 2)))[1:-1, 1:-1, 1:-1].sum())
    return bad


def test_floating_sphere_rests_half_immersed():
    run = make(FLOAT)
    names = run.timestep.names()
    assert names.index("coupling: map") < names.index("free surface: conversions") \
        < names.index("coupling: moving links")
    assert "coupling_mass_in" in run.series_columns()
    run.run(3000)
    p = run.granular.snapshot_particles()
    dx = run.units.dx
    z, v = p["position"][0, 2], p["velocity"][0, 2]
    h = surface_height(run)
    weight = 500.0 * np.pi / 6 * 0.012**3 * 9.81
    assert abs(z - h) < 1.0 * dx, (z, h)  # half immersed within one cell (measured 0.02 cells)
    assert abs(v) < 0.002, v  # at rest: 0.002 m/s moves it 0.02 cells per 100 steps (measured 9e-4)
    assert abs(p["hydro_force"][0, 2] / weight - 1.0) < 0.02, p["hydro_force"][0, 2] / weight
    assert abs(p["hydro_force"][0, :2]).max() < 1e-3 * weight  # symmetric: no side force


def test_cells_a_particle_leaves_in_air_liquid_and_surface(tmp_path):
    """The floating sphere made four times denser than the liquid sinks through the surface."""
    text = open(FLOAT).read().replace("density = 500.0", "density = 4000.0")
    assert "density = 4000.0" in text
    path = tmp_path / "sinking.toml"
    path.write_text(text)
    run = make(str(path), ["time.end=0.2"])
    fluid = next(ph for ph in run.phases if ph.name == "fluid")
    fs = fluid.surface.fs
    cp = next(ph for ph in run.phases if ph.name == "coupling").cp
    seen = {GAS: 0, FLUID: 0, INTERFACE: 0}
    for step in range(1600):
        run.run(1)
        fl = fluid.fluid.flag
        x = cp._unc[:cp.n_unc]
        for f in fl.ravel(order="K")[x]:
            seen[int(f)] = seen.get(int(f), 0) + 1
        if step % 40 == 0:
            assert fluid_touches_gas(fl) == 0
            part = fl == PARTICLE
            assert not fs.mass[part].any() and not fs.phi[part].any()
    # the sphere falls through the air, then through the surface into the liquid
    assert seen[GAS] > 0 and seen[INTERFACE] > 0 and seen[FLUID] > 0, seen


def test_mass_budget_closes_on_one_rank():
    """tests/scenes/coupling_free_surface.toml (50 grains falling into a Bingham pool), 2000
    steps on one rank: fluid_mass less the coupling's mass book stays constant to 1e-12 of the
    liquid mass (measured 1e-14) while the grains cross the surface (the same on N ranks:
    tests/mpi/test_coupling_fs_mpi.py)."""
    run = make(os.path.join(REPO, "tests", "scenes", "coupling_free_surface.toml"), ["time.end=0.2"])
    fluid = next(ph for ph in run.phases if ph.name == "fluid")
    coupling = next(ph for ph in run.phases if ph.name == "coupling")
    m0 = fluid.liquid_mass()
    b0 = m0 - coupling.mass_in()
    worst, moved = 0.0, 0.0
    for _ in range(200):
        run.run(10)
        inn = coupling.mass_in()
        worst = max(worst, abs(fluid.liquid_mass() - inn - b0) / m0)
        moved = max(moved, abs(inn - (m0 - b0)))
    assert moved > 1.0  # lattice mass: cells covered and uncovered, links
    assert worst < 1e-12, worst
