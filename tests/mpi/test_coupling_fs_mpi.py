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

from parlbm.checkpoint import read_checkpoint
from parlbm.runner import Run
from parlbm.scene import load_scene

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


def make(path, comm, out=None, sets=()):
    return Run(load_scene(path, list(sets)), comm, out, progress=False)


def gathered(run, comm):
    """(fields {name: global array}, particles {name: array sorted by id}) on every rank."""
    f = run.fields(FIELDS)
    parts = comm.allgather((run.sub.global_slices(), f))
    fields = {}
    for name in f:
        b = f[name]
        g = np.empty(tuple(run.grid.global_shape) + b.shape[3:], b.dtype)
        for sl, blk in parts:
            g[sl] = blk[name]
        fields[name] = g
    p = run.granular.snapshot_particles()
    allp = comm.allgather(p)
    cols = {k: np.concatenate([q[k] for q in allp]) for k in p}
    order = np.argsort(cols["id"])
    return fields, {k: v[order] for k, v in cols.items()}


def assert_same(a, b, what):
    fa, pa = a
    fb, pb = b
    for k in fa:
        assert np.array_equal(fa[k], fb[k]), f"{what}: field {k} differs"
    assert set(pa) == set(pb)
    for k in pa:
        assert np.array_equal(pa[k], pb[k]), f"{what}: particle {k} differs"


def serial(fn):
    """fn() on rank 0 (COMM_SELF runs), its result on every rank."""
    comm = MPI.COMM_WORLD
    out = fn() if comm.rank == 0 else None
    return comm.bcast(out, root=0)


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
    # N ranks -> checkpoint -> 1 rank
    a = make(scene_path, comm, os.path.join(shared_dir, "a")).run(N)
    path = comm.bcast(a.last_checkpoint[1], root=0)

    def one():
        b = make(scene_path, MPI.COMM_SELF, os.path.join(shared_dir, "b"))
        assert read_checkpoint(path, b) == N
        return gathered(b.run(N), MPI.COMM_SELF)

    assert_same(ref, serial(one), f"restart {comm.size} -> 1")

    # 1 rank -> checkpoint -> N ranks
    def first():
        c = make(scene_path, MPI.COMM_SELF, os.path.join(shared_dir, "c")).run(N)
        return c.last_checkpoint[1]

    path = serial(first)
    d = make(scene_path, comm, os.path.join(shared_dir, "d"))
    assert read_checkpoint(path, d) == N
    assert_same(ref, gathered(d.run(N), comm), f"restart 1 -> {comm.size}")


def test_mass_budget_closes(scene_path):
    """2000 steps on this run's ranks: the grains fall through the surface and settle; the
    budget closes to 1e-12 of the liquid mass (measured: 1e-14; on 1 rank:
    tests/test_coupling_free_surface.py)."""
    comm = MPI.COMM_WORLD
    worst, moved = budget(make(scene_path, comm, sets=["time.end=0.2"]), 2000)
    assert moved > 1.0  # lattice mass: cells covered and uncovered, links
    assert worst < 1e-12, worst
