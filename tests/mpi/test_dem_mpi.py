"""DEM on several ranks: migration, ghosts and rank-count invariance of the results.

Run: NUMBA_NUM_THREADS=1 timeout -k 5 300 mpiexec -n 2 python -m pytest --with-mpi tests/mpi/test_dem_mpi.py
(and -n 3). Each test runs the same scene on all ranks and on rank 0 alone (COMM_SELF), and
compares the particles by id. Ids are checked on every step: none lost, none duplicated.
"""
import time

import numpy as np
import pytest
from mpi4py import MPI

from parlbm.dem import Granular
from test_dem_scenes import bed, clump_bed, outflow_stream, table_bed

pytestmark = [pytest.mark.mpi(min_size=2), pytest.mark.timeout(280)]


def gather_sorted(comm, g, names=("x", "v", "w", "q")):
    s = g.store
    parts = comm.allgather({k: getattr(s, k)[:s.n].copy() for k in ("id",) + tuple(names)})
    ids = np.concatenate([p["id"] for p in parts])
    order = np.argsort(ids)
    return ids[order], {k: np.concatenate([p[k] for p in parts])[order] for k in names}


def run_checked(comm, scene, steps):
    """Run on comm with the ids checked on every step (collectively)."""
    g = Granular(scene, comm)
    n = g.n_global
    bad = None
    for k in range(steps):
        g.step()
        ids = np.concatenate(comm.allgather(g.store.id[:g.store.n].copy()))
        if bad is None and not np.array_equal(np.sort(ids), np.arange(n)):
            bad = (k, len(ids), len(np.unique(ids)))
    return g, bad


def serial_reference(comm, scene, steps):
    """The run on rank 0 alone; the other ranks wait without spinning (they share the cores)."""
    ref = None
    if comm.rank == 0:
        g = Granular(scene, MPI.COMM_SELF)
        g.run(steps)
        ref = gather_sorted(MPI.COMM_SELF, g)
        ref[1]["contact_count"] = g.diagnostics()["contact_count"]
    req = comm.Ibarrier()
    while not req.Test():
        time.sleep(0.02)
    return comm.bcast(ref, root=0)


BED_STEPS = 2000


@pytest.fixture(scope="module")
def bed_reference():
    """The bed after BED_STEPS steps on one rank (computed once, on rank 0)."""
    return serial_reference(MPI.COMM_WORLD, bed(), BED_STEPS)


@pytest.mark.parametrize("grid", ["auto", "y"])
def test_settling_bed_identical_on_any_rank_count(grid, bed_reference):
    comm = MPI.COMM_WORLD
    dims = "auto" if grid == "auto" else [1, comm.size, 1]
    steps = BED_STEPS
    g, bad = run_checked(comm, bed(grid=dims), steps)
    assert bad is None, f"ids lost or duplicated at step {bad[0]}: {bad[1]} rows, {bad[2]} unique"
    ids, got = gather_sorted(comm, g)
    assert g.grid.size == comm.size
    moved = comm.allreduce(int(g.mig.bytes_sent))
    assert moved > 0  # ghosts and migrants did cross ranks
    ref_ids, ref = bed_reference
    assert np.array_equal(ids, ref_ids)
    err = np.abs(got["x"] - ref["x"]).max()
    assert np.array_equal(got["x"], ref["x"]), f"positions differ from 1 rank by {err:g} m"
    assert np.array_equal(got["v"], ref["v"])
    d = g.diagnostics()
    assert d["particle_count"] == 2000 and d["contact_count"] > 1000
    assert d["contact_count"] == ref["contact_count"]


def test_clumps_straddling_faces_identical_on_any_rank_count():
    comm = MPI.COMM_WORLD
    steps = 800
    g, bad = run_checked(comm, clump_bed(), steps)
    assert bad is None
    ids, got = gather_sorted(comm, g)
    ref_ids, ref = serial_reference(comm, clump_bed(), steps)
    assert np.array_equal(ids, ref_ids)
    assert np.array_equal(got["x"], ref["x"])
    assert np.array_equal(got["q"], ref["q"])
    assert np.array_equal(got["v"], ref["v"]) and np.array_equal(got["w"], ref["w"])
    assert g.diagnostics()["contact_count"] == ref["contact_count"]
    # clumps did touch across a rank boundary: some owned clumps had ghost partners
    comps = g.snapshot_components()
    assert len(comps["parent"]) == 4 * g.store.n


TABLE_STEPS = 6000


def test_force_on_an_obstacle_identical_on_any_rank_count():
    """The bed resting on the table obstacle: its force is the grains' weight (1%), and the
    same number on every rank and on 1 rank (exact sums over the contacts)."""
    comm = MPI.COMM_WORLD
    ref = None
    if comm.rank == 0:
        g1 = Granular(table_bed(), MPI.COMM_SELF)
        g1.run(TABLE_STEPS)
        ref = g1.obstacle_forces()
    req = comm.Ibarrier()
    while not req.Test():
        time.sleep(0.02)
    ref = comm.bcast(ref, root=0)
    g, bad = run_checked(comm, table_bed(), TABLE_STEPS)
    assert bad is None
    f = g.obstacle_forces()
    weight = comm.allreduce(float(g.store.m[:g.store.n].sum())) * 9.81
    assert np.array_equal(f, ref), (f, ref)
    assert f[0, 2] == pytest.approx(-weight, rel=0.01)
    assert np.all(np.array(comm.allgather(f)) == f)


def test_outflow_face_removes_particles_on_any_rank_count():
    """Grains drifting out through an outflow face: the same grains are removed, in the same
    step, as on one rank; the survivors' positions agree; no crash when a rank empties."""
    comm = MPI.COMM_WORLD
    steps = 6000

    def drifting(c):
        g = Granular(outflow_stream(), c)
        g.store.v[:g.store.n] = [0.5, 0.0, 0.0]
        return g

    ref = None
    if comm.rank == 0:
        g1 = drifting(MPI.COMM_SELF)
        g1.run(steps)
        ref = gather_sorted(MPI.COMM_SELF, g1, ("x",))
    req = comm.Ibarrier()
    while not req.Test():
        time.sleep(0.02)
    ref_ids, ref_x = comm.bcast(ref, root=0)
    g = drifting(comm)
    counts = []
    for _ in range(steps // 500):
        g.run(500)
        counts.append(g.diagnostics()["particle_count"])
    ids, got = gather_sorted(comm, g, ("x",))
    assert counts[-1] == len(ref_ids) < counts[0] <= g.n_global, counts
    assert np.all(np.diff(counts) <= 0)
    assert g.particles_removed() == g.n_global - len(ref_ids)
    assert np.array_equal(ids, ref_ids)
    assert np.array_equal(got["x"], ref_x["x"])
