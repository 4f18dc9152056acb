"""The point-to-point path of the in-memory re-split (used above 2 GiB on a rank, where
Alltoallv's int counts overflow) moves the same bytes as Alltoallv, in messages of CHUNK."""
import numpy as np
import pytest
from mpi4py import MPI

import decomposition.redistribute as R

pytestmark = [pytest.mark.mpi(min_size=2), pytest.mark.timeout(120)]


def test_point_to_point_equals_alltoallv(monkeypatch):
    comm = MPI.COMM_WORLD
    me, n = comm.Get_rank(), comm.Get_size()
    parts = [(np.arange(1000 * (me + 1) + 7 * r, dtype=np.int64) % 251).astype(np.uint8) for r in range(n)]
    counts = np.array(comm.alltoall([len(p) for p in parts]))
    ref = R._alltoallv(comm, parts, counts)
    monkeypatch.setattr(R, "CHUNK", 1000)  # several messages per peer
    got = R._point_to_point(comm, parts, counts)
    assert all(np.array_equal(a, b) for a, b in zip(ref, got))
