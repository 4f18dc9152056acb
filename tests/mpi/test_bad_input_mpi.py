"""Issue 15 on 2+ ranks, in process: check.preflight gives every rank the same refusal
(process grid, memory per node, no fluid cell, unwritable output), and a checkpoint's
checksums do not depend on the decomposition (partial sums add up to the serial one).

Run: mpiexec -n 2 python -m pytest --with-mpi tests/mpi/test_bad_input_mpi.py
"""
import os

import numpy as np
import pytest
from mpi4py import MPI

from parlbm import checkpoint
from parlbm.check import preflight
from parlbm.errors import UserError
from parlbm.runner import Run
from parlbm.scene import load_scene

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SCENE = os.path.join(REPO, "tests", "scenes", "invariance.toml")

pytestmark = [pytest.mark.mpi(min_size=2), pytest.mark.timeout(300)]


def refusal(sets, out=None, env=None):
    """The message preflight raises on this rank (None: accepted); checks every rank agrees."""
    old = {k: os.environ.get(k) for k in (env or {})}
    os.environ.update(env or {})
    try:
        preflight(load_scene(SCENE, sets), MPI.COMM_WORLD, out)
        msg = None
    except UserError as exc:
        msg = str(exc)
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    assert len(set(MPI.COMM_WORLD.allgather(msg))) == 1
    return msg


def test_accepted():
    assert refusal([]) is None


def test_grid_mismatch_on_every_rank():
    size = MPI.COMM_WORLD.Get_size()
    msg = refusal([f"parallel.grid=[{size + 1}, 1, 1]"])
    assert msg.startswith(f"parallel.grid = [{size + 1}, 1, 1] has {size + 1} blocks but the job has {size} rank(s)")


def test_memory_of_the_ranks_sharing_the_node():
    est = preflight(load_scene(SCENE), MPI.COMM_WORLD)
    size = MPI.COMM_WORLD.Get_size()
    # room for one rank of this size, not for all of them on this node
    msg = refusal([], env={"PARLBM_MEMORY_LIMIT": str(int(est.per_rank * 1.5))})
    assert msg.startswith(f"memory: the run needs") and f"for {size} rank(s) on this node" in msg
    assert refusal([], env={"PARLBM_MEMORY_LIMIT": str(int(est.per_rank * size * 1.1))}) is None


def test_no_fluid_cell_and_unwritable_output(tmp_path):
    msg = refusal(["obstacle[0].min=[0.0, 0.0, 0.0]", "obstacle[0].max=[0.048, 0.024, 0.024]"])
    assert msg.startswith("fluid: the obstacles cover every cell of the domain")
    blocker = MPI.COMM_WORLD.bcast(str(tmp_path / "file"), root=0)
    if MPI.COMM_WORLD.Get_rank() == 0:
        open(blocker, "w").close()
    MPI.COMM_WORLD.Barrier()
    assert refusal([], out=os.path.join(blocker, "out")).startswith(f"--out {blocker}/out: cannot write")


def test_checksums_do_not_depend_on_the_decomposition():
    comm = MPI.COMM_WORLD
    run = Run(load_scene(SCENE), comm, None, progress=False)
    for _ in range(3):
        run.fluid.step()
    f = run.fluid
    block = np.ascontiguousarray(f.copy(f.parity)[:, 1:-1, 1:-1, 1:-1])
    start = tuple(int(s) for s in run.sub.start)
    gshape = tuple(int(n) for n in run.grid.global_shape)
    total = sum(comm.allgather(checkpoint.partial_checksum("field", block, start, gshape)))
    whole = comm.allgather((run.sub.global_slices(), block))
    g = np.empty((19,) + gshape, block.dtype)
    for sl, b in whole:
        g[(slice(None),) + sl] = b
    serial = checkpoint.partial_checksum("field", g, (0, 0, 0), gshape)
    assert checkpoint._hex(total) == checkpoint._hex(serial)
    g[3, 1, 2, 3] = np.nextafter(g[3, 1, 2, 3], 9.0)
    assert checkpoint._hex(checkpoint.partial_checksum("field", g, (0, 0, 0), gshape)) != checkpoint._hex(serial)
