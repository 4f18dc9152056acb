"""The load balancer on 2 and 3 ranks: the imbalance column, re-splits that change nothing
in the physics, nothing lost at moving bounds.

Run: NUMBA_NUM_THREADS=1 MPIEXEC_TIMEOUT=300 timeout 600 mpiexec -n 2 python -m pytest --with-mpi tests/mpi/test_balance_mpi.py
"""
import os

import numpy as np
import pytest
from mpi4py import MPI

from parlbm.runner import Run
from parlbm.scene import load_scene

pytestmark = [pytest.mark.mpi(min_size=2), pytest.mark.timeout(600)]
WORLD = MPI.COMM_WORLD
SCENES = os.path.join(os.path.dirname(os.path.dirname(__file__)), "scenes")

# A static pool behind a wall in the low half of a closed box: with 2 slabs along x all the
# liquid is on rank 0, rank 1 holds gas only. Free-slip faces: their links are visited only
# for wetted cells, so the gas rank has no wall work (the no-slip wall slots of dry cells are
# filled every step, see the report of test_imbalance_all_liquid_on_one_rank).
POOL = """
name = "pool"
[domain]
size = [0.128, 0.016, 0.064]
dx = 0.001
periodic = [false, false, false]
gravity = [0.0, 0.0, -9.81]
[time]
end = 1.0
dt = 5.0e-5
[fluid]
density = 1000.0
viscosity = 0.2
collision = "trt"
[[fluid.fill]]
shape = "box"
min = [0.0, 0.0, 0.0]
max = [{xmax}, 0.016, {zmax}]
{wall}
[boundary]
x_min = "free_slip"
x_max = "free_slip"
y_min = "free_slip"
y_max = "free_slip"
z_min = "free_slip"
z_max = "free_slip"
[output]
every = 1.0
fields = ["fill"]
"""
WALL = """[[obstacle]]
name = "wall"
shape = "box"
min = [0.060, 0.0, 0.0]
max = [0.064, 0.016, 0.064]"""


def scene_file(tmp_path, text, name="scene.toml"):
    path = tmp_path / f"{name}.{WORLD.rank}.toml"
    path.write_text(text)
    return load_scene(str(path))


def measured_imbalance(scene, steps=400):
    """The imbalance column of a series row over `steps` steps after a warm-up."""
    run = Run(scene, WORLD, None, progress=False)
    run.run(20)  # kernels loaded, first conversions done
    run.diagnostics()  # the row's interval starts here
    run.run(steps)
    return run.diagnostics()["imbalance"]


@pytest.mark.mpi(min_size=2, max_size=2)
def test_imbalance_all_liquid_on_one_rank(tmp_path):
    """All the liquid on rank 0: measured 1.65-1.71 on the 2-core VM (rank 0 1.9 ms of work per
    step, rank 1 0.4 ms). Not 2 because gas cells are not free: the stability check takes
    the moments of the whole block (0.08 ms a step on average), the flag scans of the
    rebuild (0.06), the shell moments of the face layer (0.1) and the launch of kernels on
    empty lists. The time waiting in halo exchanges is left out (it was counted as work and
    the column read 1.00)."""
    imb = measured_imbalance(scene_file(tmp_path, POOL.format(xmax=0.060, zmax=0.060, wall=WALL)))
    if WORLD.rank == 0:
        print(f"imbalance, all liquid on rank 0: {imb:.3f}")
    assert 1.45 < imb < 2.0


@pytest.mark.mpi(min_size=2, max_size=2)
def test_imbalance_symmetric_scene(tmp_path):
    """A layer of liquid over the whole floor: the same work on both ranks, about 1."""
    imb = measured_imbalance(scene_file(tmp_path, POOL.format(xmax=0.128, zmax=0.030, wall="")))
    if WORLD.rank == 0:
        print(f"imbalance, symmetric: {imb:.3f}")
    assert 0.95 <= imb < 1.15
