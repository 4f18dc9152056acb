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


@pytest.mark.parametrize("offsets", [False, True])
def test_shift_planes_moves_every_plane_to_its_new_owner(offsets):
    """A z re-split within the population buffer: each rank's new block holds, in every
    component, the planes of the global field its new z extent covers, whether the block
    stays at one base (the kept planes move) or sits at the offset of its first plane (the
    kept planes stay; parlbm.fluid.Fluid.z_offset), for cuts moving down, up and past a
    neighbour's whole block."""
    comm = MPI.COMM_WORLD
    me, size = comm.Get_rank(), comm.Get_size()
    nz, plane, ncomp = 8 * size, 6, 3
    cap = nz  # planes a block may hold
    stride = (cap + 2) * plane
    value = lambda c, k: 1000.0 * c + k + 0.5  # noqa: E731 (component c, global interior plane k)

    def z(cuts, r):
        return cuts[r], cuts[r + 1]

    def offset(cuts):
        return cuts[me] * plane if offsets else 0

    equal = [8 * r for r in range(size + 1)]
    down = [0] + [8 * r - 5 for r in range(1, size)] + [nz]
    up = [0] + [8 * r + 3 for r in range(1, size)] + [nz]
    squeeze = [0] + [nz - 4 * (size - r) for r in range(1, size)] + [nz]  # rank 0 takes most of it
    for old, new in [(equal, down), (down, up), (up, squeeze), (squeeze, equal)]:
        F = np.full(2 * ncomp * stride + nz * plane, -1.0)
        o0, o1 = z(old, me)
        base = offset(old)
        for c in range(ncomp):
            for k in range(o0, o1):
                at = base + c * stride + (k - o0 + 1) * plane
                F[at:at + plane] = value(c, k)
        spare = base + ncomp * stride
        R.shift_planes(comm, F, base, spare, ncomp, stride, plane, [z(old, r) for r in range(size)],
                       [z(new, r) for r in range(size)], new_base=offset(new) if offsets else None)
        n0, n1 = z(new, me)
        nb = offset(new)
        ok = all(np.all(F[nb + c * stride + (k - n0 + 1) * plane:][:plane] == value(c, k))
                 for c in range(ncomp) for k in range(n0, n1))
        bad = comm.allgather(not ok)
        assert not any(bad), f"{old} -> {new}: wrong planes on ranks {[r for r, b in enumerate(bad) if b]}"
