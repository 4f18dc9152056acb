"""A coupled scene (fluid + spheres and tetrahedral clumps, parlbm.phases.CouplingPhase) gives
the same bits on 1 rank and on this run's ranks: particle trajectories (positions,
velocities, orientations, hydrodynamic force and torque) and fields; and a restart on
another rank count (1 -> N, N -> 1) continues bit for bit.

Run: mpiexec -n 3 python -m pytest --with-mpi tests/mpi/test_coupling_mpi.py
"""
import os
import tempfile

import numpy as np
import pytest
from mpi4py import MPI

from coupled_state import assert_restarts_both_ways, assert_same, make, serial
from coupled_state import gathered as gathered_state

pytestmark = [pytest.mark.mpi(min_size=2), pytest.mark.timeout(600)]

N = 60  # steps before and after the checkpoint
# Spheres moving across the block cuts of 2 and 3 slabs along x (x = 18 and 12, 24 cells) and
# across the periodic face x = 0, and four tetrahedra; periodic in x and y, walls in z.
SCENE = """
name = "coupling_invariance"
[domain]
size = [0.036, 0.03, 0.024]
dx = 0.001
periodic = [true, true, false]
gravity = [0.0, 0.0, -9.81]
[time]
end = 0.012
dt = 1.0e-4
[boundary]
z_min = "no_slip"
z_max = "no_slip"
[fluid]
density = 1000.0
viscosity = 1.0
[particles]
[[particles.material]]
name = "grain"
density = 8000.0
young_modulus = 1.0e6
poisson_ratio = 0.3
restitution = 0.3
friction = 0.3
[[particles.particle]]
position = [0.0175, 0.006, 0.008]
velocity = [0.15, 0.02, 0.0]
angular_velocity = [0.0, 0.0, 20.0]
diameter = 0.006
material = "grain"
[[particles.particle]]
position = [0.0125, 0.018, 0.016]
velocity = [-0.15, 0.0, 0.01]
diameter = 0.006
material = "grain"
[[particles.particle]]
position = [0.0005, 0.012, 0.012]
velocity = [-0.12, 0.05, 0.0]
diameter = 0.005
material = "grain"
[[particles.particle]]
position = [0.0245, 0.005, 0.018]
velocity = [0.1, -0.1, 0.0]
diameter = 0.006
material = "grain"
[[particles.group]]
material = "grain"
shape = "tetrahedron"
diameter = 0.005
count = 4
region = { shape = "box", min = [0.0, 0.0, 0.003], max = [0.036, 0.024, 0.021] }
placement = "random"
seed = 11
[output]
every = 0.003
fields = ["flag", "velocity", "pressure"]
particles = true
"""


@pytest.fixture(scope="module")
def scene_path():
    path = None
    if MPI.COMM_WORLD.rank == 0:
        d = tempfile.mkdtemp(prefix="parlbm-coupling-")
        path = os.path.join(d, "coupling_invariance.toml")
        with open(path, "w") as fh:
            fh.write(SCENE)
    return MPI.COMM_WORLD.bcast(path, root=0)


@pytest.fixture
def shared_dir(tmp_path):
    return MPI.COMM_WORLD.bcast(str(tmp_path), root=0)


def gathered(run, comm):
    """(fields, particles) of the run on every rank (coupled_state.gathered)."""
    return gathered_state(run, comm, ("flag", "velocity", "pressure"))


def test_rank_invariance_and_restart(scene_path, shared_dir):
    comm = MPI.COMM_WORLD
    ref0 = serial(lambda: gathered(make(scene_path, MPI.COMM_SELF), MPI.COMM_SELF))
    ref = serial(lambda: gathered(make(scene_path, MPI.COMM_SELF).run(2 * N), MPI.COMM_SELF))
    moved = np.abs(ref[1]["position"] - ref0[1]["position"]).max(axis=0) / 1e-3
    assert moved[0] > 1.0, moved  # cells: the spheres crossed cells, the cuts and the periodic face
    assert np.abs(ref[1]["hydro_force"]).max() > 0
    assert (ref[0]["flag"] == 4).sum() > 0
    # straight on N ranks, two process grids
    for grid in ("auto", f"[1,{comm.size},1]"):
        sets = [f"parallel.grid={grid}" if grid != "auto" else 'parallel.grid="auto"']
        got = gathered(make(scene_path, comm, sets=sets).run(2 * N), comm)
        assert_same(ref, got, f"{comm.size} ranks, grid {grid}")
    assert_restarts_both_ways(scene_path, shared_dir, N, ref, gathered)


def test_resplit_continues_bit_for_bit(scene_path):
    """A load balancer's re-split (Run.resplit: the state moves to new slab bounds, the phases
    are rebuilt and load it) in the middle of a coupled run gives the straight run's bits."""
    comm = MPI.COMM_WORLD
    ref = gathered(make(scene_path, comm).run(2 * N), comm)
    a = make(scene_path, comm).run(N)
    cuts = [list(c) for c in a.grid.cuts]
    n = len(cuts[0]) - 1
    assert n == comm.size  # slabs along x (36 cells)
    cuts[0] = [0] + [int(36 * k / n) - 2 for k in range(1, n)] + [36]
    a.resplit(cuts)
    assert [list(c) for c in a.grid.cuts] == cuts
    assert_same(ref, gathered(a.run(N), comm), f"re-split to {cuts[0]}")


def test_z_capacity_resplit_continues_bit_for_bit(scene_path):
    """Slabs along z with the populations allocated at a z capacity (parallel.balance:
    balancer.grid_for; the copy stride of F above the block's cells, which every coupling
    kernel indexes with), re-split along z in the middle of the run: the straight serial
    run's bits, and the same compiled stream-collide kernels after the re-split. The box is
    30 cells tall here: 3 slabs of at least 9 planes (the coupling's ghost range)."""
    comm = MPI.COMM_WORLD
    tall = ["domain.size=[0.036, 0.03, 0.03]"]
    ref = serial(lambda: gathered(make(scene_path, MPI.COMM_SELF, sets=tall).run(2 * N), MPI.COMM_SELF))
    sets = tall + [f"parallel.grid=[1,1,{comm.size}]", "parallel.balance={every=100000}"]
    a = make(scene_path, comm, sets=sets).run(N)
    assert a.grid.z_capacity == min(30, -(-2 * 30 // comm.size))
    assert a.fluid.GS > a.fluid.G
    kernels = a.fluid.kernels
    n = comm.size
    cuts = [list(c) for c in a.grid.cuts]
    cuts[2] = [0] + [int(30 * k / n) - 1 for k in range(1, n)] + [30]
    a.resplit(cuts)
    assert a.fluid.kernels is kernels
    assert_same(ref, gathered(a.run(N), comm), f"z re-split to {cuts[2]}")
