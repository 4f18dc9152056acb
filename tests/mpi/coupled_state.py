"""Helpers of the coupled MPI tests (test_coupling_mpi.py, test_coupling_fs_mpi.py): the whole
state of a run gathered on every rank, compared bit for bit."""
import os

import numpy as np
from mpi4py import MPI

from decomposition.halo import wait_yielding
from parlbm.checkpoint import read_checkpoint
from parlbm.runner import Run
from parlbm.scene import load_scene


def make(path, comm, out=None, sets=()):
    return Run(load_scene(path, list(sets)), comm, out, progress=False)


def gathered(run, comm, names):
    """(fields {name: global array}, particles {name: array sorted by id}) on every rank."""
    f = run.fields(names)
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
    """fn() on rank 0 (COMM_SELF runs), its result on every rank. The other ranks wait giving
    their cores away (three ranks share two cores in CI; a blocking bcast would spin), and
    fail too when fn fails on rank 0."""
    comm = MPI.COMM_WORLD
    out, err = None, None
    if comm.rank == 0:
        try:
            out = fn()
        except Exception as exc:  # every rank fails, none waits for a result that never comes
            err = exc
    wait_yielding([comm.Ibarrier()])
    failed = comm.bcast(None if err is None else repr(err), root=0)
    if err is not None:
        raise err
    if failed is not None:
        raise RuntimeError(f"rank 0 failed: {failed}")
    return comm.bcast(out, root=0)


def assert_restarts_both_ways(path, shared_dir, n, ref, state):
    """A run of `path` on this run's ranks checkpointed after n steps continues on 1 rank, and
    one on 1 rank continues on this run's ranks, to the state `ref` after 2n steps, bit for
    bit; `state(run, comm)` gathers a run's state. Collective."""
    comm = MPI.COMM_WORLD
    a = make(path, comm, os.path.join(shared_dir, "a")).run(n)
    ckpt = comm.bcast(a.last_checkpoint[1], root=0)

    def one():
        b = make(path, MPI.COMM_SELF, os.path.join(shared_dir, "b"))
        assert read_checkpoint(ckpt, b) == n
        return state(b.run(n), MPI.COMM_SELF)

    assert_same(ref, serial(one), f"restart {comm.size} -> 1")

    def first():
        return make(path, MPI.COMM_SELF, os.path.join(shared_dir, "c")).run(n).last_checkpoint[1]

    ckpt = serial(first)
    d = make(path, comm, os.path.join(shared_dir, "d"))
    assert read_checkpoint(ckpt, d) == n
    assert_same(ref, state(d.run(n), comm), f"restart 1 -> {comm.size}")
