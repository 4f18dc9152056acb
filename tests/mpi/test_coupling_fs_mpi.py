"""Particles through a free surface (parlbm.phases.CouplingPhase with a FreeSurfacePhase):
grains fall from the air into a pool of a Bingham fluid and settle; spheres and tetrahedral
clumps cross the surface and the block cuts.

- The same bits on 1 rank and on this run's ranks: particle trajectories (positions,
  velocities, orientations, hydrodynamic force and torque) and fields (flag, fill,
  velocity, pressure); and a restart on another rank count (N -> 1, 1 -> N) continues bit for
  bit.
- Mass: the liquid mass less what the coupling added (series column coupling_mass_in: cells
  uncovered minus covered plus what the moving links brought in) stays constant to 1e-12
  relative on this run's ranks (on 1 rank: tests/test_coupling_free_surface.py) while the
  grains move through the surface.

Run: mpiexec -n 3 python -m pytest --with-mpi tests/mpi/test_coupling_fs_mpi.py
"""
import os

import numpy as np
import pytest
from mpi4py import MPI

from coupled_state import assert_restarts_both_ways, assert_same, make, serial
from coupled_state import gathered as gathered_state

pytestmark = [pytest.mark.mpi(min_size=2), pytest.mark.timeout(900)]

N = 250  # steps before and after the checkpoint (grains cross the surface in both halves)
# 36 x 12 x 24 cells; slabs along x on 2 and 3 ranks (cuts at 18, and 12 and 24); a pool
# 10 cells deep; 50 grains (d = 3 mm: 3 cells, spheres and tetrahedra) start in the air
# above it (they land within 500 steps) and in the surface layer.
SCENE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenes",
                     "coupling_free_surface.toml")

FIELDS = ("flag", "fill", "velocity", "pressure")


@pytest.fixture(scope="module")
def scene_path():
    return SCENE


@pytest.fixture
def shared_dir(tmp_path):
    return MPI.COMM_WORLD.bcast(str(tmp_path), root=0)


def budget(run, steps, every=10):
    """The liquid mass less the coupling's mass book, every `every` steps over `steps` steps:
    the largest relative change, and the mass (lattice) the coupling moved meanwhile."""
    fluid = next(ph for ph in run.phases if ph.name == "fluid")
    coupling = next(ph for ph in run.phases if ph.name == "coupling")
    m0 = fluid.liquid_mass()
    b0 = m0 - coupling.mass_in()
    worst, moved = 0.0, 0.0
    for _ in range(steps // every):
        run.run(every)
        inn = coupling.mass_in()
        worst = max(worst, abs(fluid.liquid_mass() - inn - b0) / m0)
        moved = max(moved, abs(inn - (m0 - b0)))
    return worst, moved


def gathered(run, comm):
    """(fields, particles) of the run on every rank (coupled_state.gathered)."""
    return gathered_state(run, comm, FIELDS)


def test_rank_invariance_and_restart(scene_path, shared_dir):
    comm = MPI.COMM_WORLD
    ref0 = serial(lambda: gathered(make(scene_path, MPI.COMM_SELF), MPI.COMM_SELF))
    ref = serial(lambda: gathered(make(scene_path, MPI.COMM_SELF).run(2 * N), MPI.COMM_SELF))
    z0, z1 = ref0[1]["position"][:, 2], ref[1]["position"][:, 2]
    surface = 0.010
    assert ((z0 > surface + 0.0015) & (z1 < surface)).sum() >= 10  # grains fell through the surface
    assert np.abs(ref[1]["hydro_force"]).max() > 0
    assert (ref[0]["flag"] == 4).sum() > 0 and (ref[0]["flag"] == 2).sum() > 0
    got = gathered(make(scene_path, comm).run(2 * N), comm)
    assert_same(ref, got, f"{comm.size} ranks")
    assert_restarts_both_ways(scene_path, shared_dir, N, ref, gathered)


def test_mass_budget_closes(scene_path):
    """2000 steps on this run's ranks: the grains fall through the surface and settle; the
    budget closes to 1e-12 of the liquid mass (measured: 1e-14; on 1 rank:
    tests/test_coupling_free_surface.py)."""
    comm = MPI.COMM_WORLD
    worst, moved = budget(make(scene_path, comm, sets=["time.end=0.2"]), 2000)
    assert moved > 1.0  # lattice mass: cells covered and uncovered, links
    assert worst < 1e-12, worst
