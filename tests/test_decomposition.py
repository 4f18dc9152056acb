"""Serial tests of decomposition: split, process grid geometry (fake multi-rank grids), halos on one rank."""
import itertools

import numpy as np
import pytest
from hypothesis import given, strategies as st
from mpi4py import MPI

from decomposition.cartesian import ProcessGrid, Subdomain, auto_dims, split_extent
from decomposition.halo import OFFSETS, HaloExchange, selected_components
from decomposition.testing import expected_exchange, expected_reverse

# Lattice velocities, local to the tests (the package knows no LBM).
D3Q19 = np.array([(0, 0, 0), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1),
                  (1, 1, 0), (-1, -1, 0), (1, -1, 0), (-1, 1, 0), (1, 0, 1), (-1, 0, -1),
                  (1, 0, -1), (-1, 0, 1), (0, 1, 1), (0, -1, -1), (0, 1, -1), (0, -1, 1)])
D3Q27 = np.array(list(itertools.product((-1, 0, 1), repeat=3)))
PERIODICS = list(itertools.product((False, True), repeat=3))


def f_float(i, j, k, q):
    return (((q * 32 + i) * 32 + j) * 32 + k + 1).astype(np.float64)


def f_u8(i, j, k, q):
    return ((i * 37 + j * 11 + k * 5 + q * 101) % 251 + 1).astype(np.uint8)


# ---------------------------------------------------------------- split and grids

@given(st.integers(1, 400).flatmap(lambda n: st.tuples(st.just(n), st.integers(1, n))))
def test_split_extent_tiles_exactly(np_):
    n, p = np_
    blocks = [split_extent(n, p, r) for r in range(p)]
    assert blocks[0][0] == 0 and blocks[-1][1] == n
    assert all(a[1] == b[0] for a, b in zip(blocks, blocks[1:]))
    sizes = [b - a for a, b in blocks]
    assert min(sizes) >= 1 and max(sizes) - min(sizes) <= 1
    assert sizes == sorted(sizes, reverse=True)  # the first n % p blocks are the larger ones
    assert sum(s > n // p for s in sizes) == n % p


def test_split_extent_refuses():
    with pytest.raises(ValueError):
        split_extent(3, 4, 0)
    with pytest.raises(ValueError):
        split_extent(10, 2, 2)
    assert split_extent(10, 3, 0) == (0, 4) and split_extent(10, 3, 2) == (7, 10)


def test_auto_dims():
    assert auto_dims(4, (10, 20, 5), False) == (1, 4, 1)
    assert auto_dims(2, (8, 8, 4), (True, False, False)) == (2, 1, 1)  # tie: lowest axis
    assert auto_dims(3, (4, 5, 5), False) == (1, 3, 1)
    assert auto_dims(1, (2, 3, 4), False) == (1, 1, 1)
    with pytest.raises(ValueError, match="axis z of 3 cells into 4 blocks"):
        auto_dims(4, (2, 2, 3), False)


def test_grid_validation():
    with pytest.raises(ValueError, match="must equal the number of ranks"):
        ProcessGrid.geometry(4, 0, (8, 8, 8), False, dims=(2, 1, 1))
    with pytest.raises(ValueError, match="axis y"):
        ProcessGrid.geometry(4, 0, (8, 3, 8), False, dims=(1, 4, 1))
    with pytest.raises(ValueError):
        ProcessGrid.geometry(2, 0, (8, 8, 8), False, dims="slabs")
    g = ProcessGrid(MPI.COMM_SELF, (5, 4, 3), True)
    assert (g.size, g.rank, g.dims, g.coords, g.periodic) == (1, 0, (1, 1, 1), (0, 0, 0), (True,) * 3)


@pytest.mark.parametrize("dims", [(2, 3, 1), (1, 1, 4), (3, 2, 2)])
@pytest.mark.parametrize("periodic", [(False, False, False), (True, False, True), (True, True, True)])
def test_grid_geometry(dims, periodic):
    shape = (7, 6, 5)
    size = int(np.prod(dims))
    grids = [ProcessGrid.geometry(size, r, shape, periodic, dims) for r in range(size)]
    owner = -np.ones(shape, dtype=int)
    for r, g in enumerate(grids):
        cx, cy, cz = g.coords
        assert r == (cx * dims[1] + cy) * dims[2] + cz == g.rank_of(g.coords)
        (i0, i1), (j0, j1), (k0, k1) = g.extent()
        assert (owner[i0:i1, j0:j1, k0:k1] == -1).all()
        owner[i0:i1, j0:j1, k0:k1] = r
        for d in OFFSETS:
            c = [g.coords[a] + d[a] for a in range(3)]
            inside = all(0 <= c[a] < dims[a] or periodic[a] for a in range(3))
            nb = g.neighbour(d)
            if not inside:
                assert nb == MPI.PROC_NULL
                continue
            assert nb == g.rank_of([c[a] % dims[a] for a in range(3)])
            assert grids[nb].neighbour(tuple(-x for x in d)) == r
    assert (owner >= 0).all()
    g = grids[0]
    for i, j, k in itertools.product(*map(range, shape)):
        assert g.owner_of_cell(i, j, k) == owner[i, j, k]
    with pytest.raises(ValueError):
        g.owner_of_cell(7, 0, 0)
    # points: cell centres, block boundaries (upper block), the upper face (last block)
    origin, dx = np.array([-1.0, 0.5, 2.0]), 0.1
    centres = np.array(list(itertools.product(*map(range, shape)))) + 0.5
    np.testing.assert_array_equal(g.owner_of_point(origin + centres * dx, origin, dx), owner.reshape(-1))
    for r, gr in enumerate(grids):
        lo = origin + np.array([e[0] for e in gr.extent()]) * dx
        assert g.owner_of_point(lo, origin, dx) == r
        stop = [e[1] for e in gr.extent()]
        hi = origin + np.array(stop) * dx
        up = [c + (s < n) for c, s, n in zip(gr.coords, stop, shape)]
        assert g.owner_of_point(hi, origin, dx) == g.rank_of(up)
    with pytest.raises(ValueError, match="outside"):
        g.owner_of_point(origin - 1e-9, origin, dx)
    with pytest.raises(ValueError, match="outside"):
        g.owner_of_point([[0.0, 0.6, 2.1], [np.nan, 0.6, 2.1]], origin, dx)


def test_self_neighbour_and_two_blocks():
    g = ProcessGrid.geometry(2, 0, (6, 4, 4), (True, True, False), dims=(2, 1, 1))
    assert g.neighbour((1, 0, 0)) == g.neighbour((-1, 0, 0)) == 1
    assert g.neighbour((0, 1, 0)) == 0 and g.neighbour((0, 0, 1)) == MPI.PROC_NULL
    assert g.neighbour((1, -1, 0)) == 1


def test_subdomain():
    g = ProcessGrid.geometry(3, 2, (10, 4, 5), (True, False, False), dims=(3, 1, 1))
    sub = Subdomain(g)
    assert sub.start.tolist() == [7, 0, 0] and sub.shape.tolist() == [3, 4, 5] and sub.ghost == 1
    assert sub.ghosted_shape == (5, 6, 7)
    a = sub.zeros(np.float32, components=(19,))
    assert a.shape == (19, 5, 6, 7) and a.dtype == np.float32 and not a.any()
    assert sub.empty(np.uint8).shape == (5, 6, 7) and sub.empty(components=3).shape == (3, 5, 6, 7)
    v = sub.interior(a)
    assert v.shape == (19, 3, 4, 5) and np.shares_memory(v, a)
    raw, wrapped = sub.global_indices(), sub.global_indices(wrapped=True)
    assert raw[0].tolist() == [6, 7, 8, 9, 10] and wrapped[0].tolist() == [6, 7, 8, 9, 0]
    assert raw[1].tolist() == wrapped[1].tolist() == [-1, 0, 1, 2, 3, 4]
    gi, gj, gk = sub.global_index_grids(wrapped=True)
    assert gi.shape == (5, 1, 1) and gk.shape == (1, 1, 7) and gk.ravel().tolist() == list(range(-1, 6))
    glob = np.zeros((10, 4, 5))
    glob[sub.global_slices()] = 1
    assert glob.sum() == 60 and glob[7:].all()


def test_d3q19_selection_counts():
    counts = {1: set(), 2: set(), 3: set()}
    for d in OFFSETS:
        counts[int(np.abs(d).sum())].add(len(selected_components(D3Q19, d)))
    assert counts == {1: {5}, 2: {1}, 3: {0}}
    assert selected_components(D3Q19, (1, 0, 0)).tolist() == [1, 7, 9, 11, 13]


# ---------------------------------------------------------------- halos on one rank

def _self_sub(shape, periodic):
    return Subdomain(ProcessGrid(MPI.COMM_SELF, shape, periodic))


@pytest.mark.parametrize("periodic", PERIODICS)
@pytest.mark.parametrize("mode", ["vector", "u8", "d3q19", "d3q27"])
def test_self_exchange(periodic, mode):
    shape = (4, 3, 5)
    sub = _self_sub(shape, periodic)
    stencil = {"d3q19": D3Q19, "d3q27": D3Q27}.get(mode)
    ncomp = {"vector": 2, "u8": 1}.get(mode, len(stencil) if stencil is not None else 0)
    f, dtype, sentinel = (f_u8, np.uint8, 0) if mode == "u8" else (f_float, np.float64, -7.0)
    arr = sub.empty(dtype, components=() if mode == "u8" else (ncomp,))
    arr[...] = sentinel
    gi, gj, gk = sub.global_index_grids()
    a4 = arr.reshape((-1,) + sub.ghosted_shape)
    for q in range(ncomp):
        sub.interior(a4[q])[...] = f(gi, gj, gk, q)[1:-1, 1:-1, 1:-1]
    HaloExchange(sub, arr, stencil).exchange()
    want = expected_exchange(sub.start, sub.shape, shape, periodic, f, ncomp, stencil, sentinel, dtype)
    np.testing.assert_array_equal(a4, want)
    if all(periodic) and stencil is None:  # independent check: a periodic pad
        for q in range(ncomp):
            np.testing.assert_array_equal(a4[q], np.pad(sub.interior(a4[q]), 1, mode="wrap"))


@pytest.mark.parametrize("periodic", PERIODICS)
@pytest.mark.parametrize("stencil", [None, D3Q19])
def test_self_reverse(periodic, stencil):
    shape = (3, 4, 5)
    sub = _self_sub(shape, periodic)
    rng = np.random.default_rng(7)
    arr = rng.integers(0, 100, size=(19,) + sub.ghosted_shape).astype(np.float64)
    before = arr.copy()
    HaloExchange(sub, arr, stencil).reverse()
    want = expected_reverse([(sub.start, sub.shape)], [before], shape, periodic, stencil)[0]
    np.testing.assert_array_equal(arr, want)
    # floats of many magnitudes: the periodic images are added in ghost-side order (the bits
    # show the order), the order the MPI messages are added in on more ranks
    flt = rng.standard_normal(arr.shape) * 10.0 ** rng.uniform(-8, 8, arr.shape)
    want = expected_reverse([(sub.start, sub.shape)], [flt.copy()], shape, periodic, stencil)[0]
    HaloExchange(sub, flt, stencil).reverse()
    np.testing.assert_array_equal(flt, want)
    if all(periodic):
        assert arr.sum() == before.sum()
        if stencil is None:  # independent check: fold the ghost layer onto the opposite faces
            fold = before.copy()
            for ax in (1, 2, 3):
                lo, hi = [slice(None)] * 4, [slice(None)] * 4
                lo[ax], hi[ax] = 1, -2
                fold[tuple(lo)] += fold.take(-1, axis=ax)
                fold[tuple(hi)] += fold.take(0, axis=ax)
            np.testing.assert_array_equal(sub.interior(arr), sub.interior(fold))
            ghosts = arr.copy()
            ghosts[:, 1:-1, 1:-1, 1:-1] = 0
            assert not ghosts.any()


def test_start_finish_protocol_and_refusals():
    sub = _self_sub((3, 3, 3), True)
    arr = sub.zeros()
    h = HaloExchange(sub, arr)
    h.start()
    with pytest.raises(RuntimeError):
        h.start()
    h.finish()
    with pytest.raises(RuntimeError):
        h.finish()
    with pytest.raises(ValueError, match="without a copy"):
        HaloExchange(sub, np.zeros((3, 2, 5, 5, 5)).transpose(1, 0, 2, 3, 4))
    view = np.zeros((2, 5, 5, 5))[1]  # a view is fine as long as it needs no copy
    view[1, 1, 1] = 5  # an interior corner cell: 7 periodic images in the ghosts
    HaloExchange(sub, view).exchange()
    assert view.sum() == 8 * 5 and view[4, 4, 4] == view[1, 4, 1] == 5
    with pytest.raises(ValueError, match="ghosted shape"):
        HaloExchange(sub, np.zeros((3, 3, 3)))
    with pytest.raises(ValueError, match="stencil"):
        HaloExchange(sub, sub.zeros(components=18), D3Q19)
    geo = Subdomain(ProcessGrid.geometry(2, 0, (4, 4, 4), True, (2, 1, 1)))
    with pytest.raises(ValueError, match="communicator"):
        HaloExchange(geo, geo.zeros())


def test_explicit_cuts_set_extents_and_owners():
    """A process grid with uneven per-axis cuts (a load balancer's): each block's extent comes
    from the cuts, the blocks tile the lattice, and the owner of every cell and of points on
    the bounds is the block whose extent holds it."""
    shape, dims, cuts = (20, 6, 9), (3, 1, 2), ((0, 2, 13, 20), (0, 6), (0, 7, 9))
    owner = np.full(shape, -1)
    for rank in range(6):
        g = ProcessGrid.geometry(6, rank, shape, (False, True, False), dims, cuts)
        (i0, i1), (j0, j1), (k0, k1) = g.extent()
        assert (i0, i1) == cuts[0][g.coords[0]:g.coords[0] + 2] and (k0, k1) == cuts[2][g.coords[2]:g.coords[2] + 2]
        assert np.all(owner[i0:i1, j0:j1, k0:k1] == -1)
        owner[i0:i1, j0:j1, k0:k1] = rank
        assert tuple(int(n) for n in Subdomain(g).shape) == (i1 - i0, j1 - j0, k1 - k0)
        assert g.block_widths(0) == [2, 11, 7]
    assert np.all(owner >= 0)
    g = ProcessGrid.geometry(6, 0, shape, (False, True, False), dims, cuts)
    for i, j, k in [(0, 0, 0), (1, 5, 6), (2, 0, 7), (12, 3, 8), (13, 0, 0), (19, 5, 8)]:
        assert g.owner_of_cell(i, j, k) == owner[i, j, k]
    pts = np.array([[2.0, 0.5, 7.0], [12.999, 5.9, 6.999], [20.0, 6.0, 9.0]])  # dx = 1: bounds at the cuts
    assert list(g.owner_of_point(pts, (0, 0, 0), 1.0)) == [owner[2, 0, 7], owner[12, 5, 6], owner[19, 5, 8]]
    with pytest.raises(ValueError, match="cuts along x"):
        ProcessGrid.geometry(6, 0, shape, (False, True, False), dims, ((0, 13, 13, 20), (0, 6), (0, 7, 9)))
    with pytest.raises(ValueError, match="cuts along z"):
        ProcessGrid.geometry(6, 0, shape, (False, True, False), dims, ((0, 2, 13, 20), (0, 6), (0, 9)))
