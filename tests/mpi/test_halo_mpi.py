"""Halo exchange under mpiexec -n 2, 3, 4: every ghost with a source holds its owner's value.

Run: mpiexec -n N python -m pytest --with-mpi tests/mpi/test_halo_mpi.py
Every check is reduced over all ranks before asserting, so ranks fail together and stay in step.
"""
import itertools

import numpy as np
import pytest
from mpi4py import MPI

from decomposition.cartesian import ProcessGrid, Subdomain
from decomposition.halo import HaloExchange
from decomposition.testing import expected_exchange, expected_reverse

COMM = MPI.COMM_WORLD
SHAPE = (7, 6, 5)
PERIODICS = list(itertools.product((False, True), repeat=3))
D3Q19 = np.array([(0, 0, 0), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1),
                  (1, 1, 0), (-1, -1, 0), (1, -1, 0), (-1, 1, 0), (1, 0, 1), (-1, 0, -1),
                  (1, 0, -1), (-1, 0, 1), (0, 1, 1), (0, -1, -1), (0, 1, -1), (0, -1, 1)])
D3Q27 = np.array(list(itertools.product((-1, 0, 1), repeat=3)))
STENCILS = {"vector": None, "u8": None, "float": None, "d3q19": D3Q19, "d3q27": D3Q27}


def all_dims(size):
    """'auto' and every (px, py, pz) with product size that fits SHAPE (e.g. (2, 2, 1) for 4)."""
    out = ["auto"]
    for px, py in itertools.product(range(1, size + 1), repeat=2):
        if size % (px * py) == 0:
            d = (px, py, size // (px * py))
            if all(p <= n for p, n in zip(d, SHAPE)):
                out.append(d)
    return out


def f_float(i, j, k, q):
    return (((q * 32 + i) * 32 + j) * 32 + k + 1).astype(np.float64)


def f_u8(i, j, k, q):
    return ((i * 37 + j * 11 + k * 5 + q * 101) % 251 + 1).astype(np.uint8)


def check_all(ok, what):
    bad = COMM.allgather(not ok)
    assert not any(bad), f"{what}: wrong on ranks {[r for r, b in enumerate(bad) if b]}"


def make_field(sub, mode):
    """Field of the mode with sentinel ghosts and f(global index, q) inside; also (f, ncomp, sentinel, dtype)."""
    stencil = STENCILS[mode]
    ncomp = len(stencil) if stencil is not None else {"vector": 3}.get(mode, 1)
    f, dtype, sentinel = (f_u8, np.uint8, 0) if mode == "u8" else (f_float, np.float64, -7.0)
    arr = sub.empty(dtype, components=(ncomp,) if mode not in ("u8", "float") else ())
    arr[...] = sentinel
    a4 = arr.reshape((ncomp,) + sub.ghosted_shape)
    gi, gj, gk = sub.global_index_grids()
    for q in range(ncomp):
        sub.interior(a4[q])[...] = f(gi, gj, gk, q)[1:-1, 1:-1, 1:-1]
    return arr, a4, (f, ncomp, sentinel, dtype)


pytestmark = pytest.mark.mpi(min_size=2)


@pytest.mark.parametrize("periodic", PERIODICS)
@pytest.mark.parametrize("mode", list(STENCILS))
def test_exchange_matches_owner_values(periodic, mode):
    for dims in all_dims(COMM.size):
        sub = Subdomain(ProcessGrid(COMM, SHAPE, periodic, dims))
        arr, a4, (f, ncomp, sentinel, dtype) = make_field(sub, mode)
        HaloExchange(sub, arr, STENCILS[mode]).exchange()
        want = expected_exchange(sub.start, sub.shape, SHAPE, periodic, f, ncomp, STENCILS[mode], sentinel, dtype)
        check_all(np.array_equal(a4, want), f"exchange dims={dims} periodic={periodic} mode={mode}")


@pytest.mark.parametrize("periodic", [(False, False, False), (True, True, True), (True, False, True)])
@pytest.mark.parametrize("stencil", [None, D3Q19])
def test_reverse_accumulates_and_conserves(periodic, stencil):
    for dims in all_dims(COMM.size):
        sub = Subdomain(ProcessGrid(COMM, SHAPE, periodic, dims))
        rng = np.random.default_rng(100 + COMM.rank)
        arr = rng.integers(0, 1000, size=(19,) + sub.ghosted_shape).astype(np.float64)
        before = arr.copy()
        blocks = COMM.allgather((sub.start, sub.shape))
        all_before = COMM.allgather(before)
        HaloExchange(sub, arr, stencil).reverse()
        want = expected_reverse(blocks, all_before, SHAPE, periodic, stencil)[COMM.rank]
        check_all(np.array_equal(arr, want), f"reverse dims={dims} periodic={periodic}")
        # integer-valued floats: the sum over all cells (ghosts included) is exactly conserved
        total_before, total_after = COMM.allreduce(before.sum()), COMM.allreduce(arr.sum())
        assert total_after == total_before
        if all(periodic) and stencil is None:  # every ghost had an owner: all mass is inside now
            assert COMM.allreduce(sub.interior(arr).sum()) == total_before
        # floats of many magnitudes, where the order of the additions shows in the bits: the
        # images are added in ghost-side order on any decomposition (local or remote alike)
        arr = rng.standard_normal((19,) + sub.ghosted_shape) * 10.0 ** rng.uniform(-8, 8, (19,) + sub.ghosted_shape)
        all_before = COMM.allgather(arr.copy())
        HaloExchange(sub, arr, stencil).reverse()
        want = expected_reverse(blocks, all_before, SHAPE, periodic, stencil)[COMM.rank]
        check_all(np.array_equal(arr, want), f"float reverse order dims={dims} periodic={periodic}")


@pytest.mark.parametrize("mode", ["vector", "d3q19"])
def test_start_finish_with_work_between(mode):
    periodic = (True, False, True)
    for dims in all_dims(COMM.size):
        sub = Subdomain(ProcessGrid(COMM, SHAPE, periodic, dims))
        ref, _, _ = make_field(sub, mode)
        arr, other = ref.copy(), make_field(sub, "u8")[0]
        HaloExchange(sub, ref, STENCILS[mode]).exchange()
        h1 = HaloExchange(sub, arr, STENCILS[mode])
        h2 = HaloExchange(sub, other, tag_offset=64)  # a second field in flight at the same time
        h1.start()
        h2.start()
        arr[..., 2:-2, 2:-2, 2:-2] *= 2  # interior work away from the boundary layer
        h2.finish()
        h1.finish()
        ref[..., 2:-2, 2:-2, 2:-2] *= 2
        check_all(np.array_equal(arr, ref), f"start/finish dims={dims}")
        other2 = make_field(sub, "u8")[0]
        HaloExchange(sub, other2).exchange()
        check_all(np.array_equal(other, other2), f"concurrent second field dims={dims}")


def test_two_blocks_on_periodic_axis_distinguish_sides():
    """With 2 blocks along periodic x, left and right neighbour are one rank: the tags keep them apart."""
    if COMM.size != 2:
        pytest.skip("needs exactly 2 ranks")
    sub = Subdomain(ProcessGrid(COMM, (4, 3, 3), (True, False, False), (2, 1, 1)))
    arr = sub.zeros()
    sub.interior(arr)[...] = sub.global_index_grids()[0][1:-1] + 1.0
    HaloExchange(sub, arr).exchange()
    lo, hi = arr[0, 1:-1, 1:-1], arr[-1, 1:-1, 1:-1]
    want_lo, want_hi = (4.0, 3.0) if COMM.rank == 0 else (2.0, 1.0)
    check_all(bool((lo == want_lo).all() and (hi == want_hi).all()), "periodic pair sides")


def _flat_field(sub, ncomp, sentinel):
    """A flat field, component c of flat cell x (x fastest) at c * G + x, sentinel ghosts and
    f_float(global index, c) inside; and its (ncomp, nx, ny, nz) view."""
    nx, ny, nz = sub.ghosted_shape
    G = nx * ny * nz
    field = np.full(ncomp * G, sentinel)
    a = field.reshape((ncomp, nz, ny, nx)).transpose(0, 3, 2, 1)
    gi, gj, gk = sub.global_index_grids()
    for q in range(ncomp):
        a[q, 1:-1, 1:-1, 1:-1] = f_float(gi, gj, gk, q)[1:-1, 1:-1, 1:-1]
    return field, a


@pytest.mark.parametrize("periodic", [(False, False, False), (True, True, True), (True, False, True)])
@pytest.mark.parametrize("stencil", [None, D3Q19])
def test_selected_halo_sends_the_cells_whose_flag_passes(periodic, stencil):
    """SelectedHalo: a ghost whose flag passes holds its owner's value (as HaloExchange would
    give it), any other ghost keeps what it held; the flags of a cell are the same on its
    owner and in the neighbours' ghosts (a pattern of the global index)."""
    from decomposition.halo import SelectedHalo

    table = np.zeros(256, np.uint8)
    table[[1, 3]] = 1
    for dims in all_dims(COMM.size):
        sub = Subdomain(ProcessGrid(COMM, SHAPE, periodic, dims))
        ncomp = 19 if stencil is not None else 4
        field, a = _flat_field(sub, ncomp, -7.0)
        gi, gj, gk = sub.global_index_grids(wrapped=True)
        flag = np.asfortranarray(((gi + 2 * gj + 3 * gk) % 4).astype(np.uint8))
        dense = a.copy()
        HaloExchange(sub, dense, stencil).exchange()
        h = SelectedHalo(sub, field, a.shape[1] * a.shape[2] * a.shape[3], flag.ravel(order="K"), table,
                         stencil=stencil, ncomp=ncomp, tag_offset=50)
        h.start()
        h.finish()
        passes = table[flag].astype(bool)[None]
        want = np.where(passes, dense, -7.0)
        want[:, 1:-1, 1:-1, 1:-1] = dense[:, 1:-1, 1:-1, 1:-1]
        check_all(np.array_equal(a, want), f"selected halo dims={dims} periodic={periodic}")


def test_selected_halo_says_when_the_flags_of_sender_and_receiver_differ():
    """z slabs: every rank but the lowest gets a message from below into its low ghost plane;
    with those ghosts' flags not the sender's the count of values differs: a RuntimeError."""
    from decomposition.halo import SelectedHalo

    table = np.zeros(256, np.uint8)
    table[1] = 1
    sub = Subdomain(ProcessGrid(COMM, (4, 3, 2 * COMM.size), (False, False, False), (1, 1, COMM.size)))
    field, a = _flat_field(sub, 4, -7.0)
    gi, gj, gk = sub.global_index_grids(wrapped=True)
    flag = np.asfortranarray(((gi + gj + gk) % 2).astype(np.uint8))
    flag[:, :, 0] = 1  # not what the rank below has there
    h = SelectedHalo(sub, field, a[0].size, flag.ravel(order="K"), table, ncomp=4)
    h.start()
    try:
        h.finish()
        raised = False
    except RuntimeError as exc:
        raised = "the flags differ" in str(exc)
    check_all(raised == (COMM.rank > 0), "count check")
