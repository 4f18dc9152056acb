"""Open faces on 2+ ranks: the mass that came in (boundary_mass_in, an exact fixed-point sum
per link, kernels.boundary.open_link_flux) has the same bits as on one rank, and the budget
closes.

Run: mpiexec -n 3 python -m pytest --with-mpi tests/mpi/test_boundaries_mpi.py
"""
import os

import numpy as np
import pytest
from mpi4py import MPI

from parlbm.runner import Run
from parlbm.scene import load_scene

# It compares a run split over the ranks with the same run on one rank: it needs 2 ranks or
# more, and tools/run_tests.sh runs it on 2 and on 3 (the serial pass leaves the mpi tests out).
pytestmark = [pytest.mark.mpi(min_size=2), pytest.mark.timeout(300)]

SCENE = os.path.join(os.path.dirname(os.path.dirname(__file__)), "scenes", "open_channel.toml")


def test_boundary_mass_in_on_any_rank_count():
    rows = []
    for comm in (MPI.COMM_WORLD, MPI.COMM_SELF):
        run = Run(load_scene(SCENE), comm, None, progress=False)
        first = run.diagnostics()
        run.run(300)
        rows.append((first, run.diagnostics()))
    (p0, p1), (s0, s1) = rows
    assert p1["boundary_mass_in"] == s1["boundary_mass_in"]  # the same bits
    assert p1["fluid_mass"] == s1["fluid_mass"]
    assert abs(s1["boundary_mass_in"]) > 1e-3 * s0["fluid_mass"]  # the budget term is not trivial
    gained = p1["fluid_mass"] - p0["fluid_mass"]
    assert abs(gained - p1["boundary_mass_in"]) < 1e-12 * p0["fluid_mass"]
    assert np.isfinite(p1["kinetic_energy"])
