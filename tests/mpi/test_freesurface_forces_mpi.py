"""Obstacle forces of a free-surface run on 2+ ranks: the same as on one rank.

Run: mpiexec -n 3 python -m pytest --with-mpi tests/mpi/test_freesurface_forces_mpi.py
"""
import numpy as np
import pytest
from mpi4py import MPI

from parlbm.runner import Run
from parlbm.scene import scene_from_dict
from fluidcases import BUOYANCY_N, buoyancy_tank

# It compares a run split over the ranks with the same run on one rank: it needs 2 ranks or
# more, and tools/run_tests.sh runs it on 2 and on 3 (the serial pass leaves the mpi tests out).
pytestmark = [pytest.mark.mpi(min_size=2), pytest.mark.timeout(300)]


def test_buoyancy_on_any_rank_count():
    """The half-immersed cube of fluidcases.buoyancy_tank on all ranks (slabs cut it) and on
    each rank alone: the same force, to the bit (an exact sum over the links), within 1% of
    rho g V_submerged."""
    world = MPI.COMM_WORLD
    rows = []
    for comm in (world, MPI.COMM_SELF):
        run = Run(scene_from_dict(buoyancy_tank()), comm, None, progress=False)
        run.run(300)
        rows.append(run.diagnostics())
    par, one = (np.array([r[f"obstacle.block.force_{a}"] for a in "xyz"]) for r in rows)
    assert np.array_equal(par, one), (par, one)
    assert abs(par[2] / BUOYANCY_N - 1) < 0.01
