"""Cartesian block decomposition: process grid, block extents, neighbours, owners, subdomains.

Arrays use the index order [i, j, k] = [x, y, z] (C order, z fastest), optionally with
leading component axes. Ranks are numbered ``rank = (cx*py + cy)*pz + cz`` (no
``MPI.Compute_dims``), so the mapping is the same for every MPI implementation.
Nothing here communicates: every call is local.
"""
from __future__ import annotations

import numpy as np
from mpi4py import MPI

AXES = "xyz"
PROC_NULL = MPI.PROC_NULL


def _shape3(global_shape):
    shape = tuple(int(n) for n in global_shape)
    if len(shape) != 3 or min(shape) < 1:
        raise ValueError(f"global_shape must be 3 positive cell counts (nx, ny, nz), got {global_shape!r}")
    return shape


def _periodic3(periodic):
    if np.ndim(periodic) == 0:
        return (bool(periodic),) * 3
    per = tuple(bool(p) for p in periodic)
    if len(per) != 3:
        raise ValueError(f"periodic must be one bool or 3 bools (x, y, z), got {periodic!r}")
    return per


def _check_dims(dims, shape):
    try:
        dims = tuple(int(p) for p in dims)
    except (TypeError, ValueError):
        raise ValueError(f"process grid must be 'auto' or [px, py, pz], got {dims!r}") from None
    if len(dims) != 3 or min(dims) < 1:
        raise ValueError(f"process grid must be 'auto' or 3 positive ints [px, py, pz], got {list(dims)}")
    for a in range(3):
        if shape[a] < dims[a]:
            raise ValueError(
                f"cannot split axis {AXES[a]} of {shape[a]} cells into {dims[a]} blocks "
                f"(process grid {list(dims)}, lattice {list(shape)}): every block needs at least one "
                f"cell; use fewer ranks, another process grid or a finer lattice")
    return dims


def auto_dims(nranks, global_shape, periodic=False):
    """The "auto" process grid: slabs along the longest axis (ties: lowest axis index).

    All ``nranks`` ranks go on that axis. ``periodic`` does not change the choice (accepted so
    that a smarter rule can use it later). Raises ValueError if that axis has fewer cells
    than ranks.
    """
    shape = _shape3(global_shape)
    _periodic3(periodic)
    if int(nranks) < 1:
        raise ValueError(f"nranks must be >= 1, got {nranks}")
    dims = [1, 1, 1]
    dims[int(np.argmax(shape))] = int(nranks)  # argmax returns the first maximum
    return _check_dims(dims, shape)


def split_extent(n, p, r):
    """Cells ``[start, stop)`` of block ``r`` when ``n`` cells are split into ``p`` blocks.

    The first ``n % p`` blocks get one cell more than the others.
    """
    n, p, r = int(n), int(p), int(r)
    if not 1 <= p <= n:
        raise ValueError(f"cannot split {n} cells into {p} blocks (need 1 <= p <= n)")
    if not 0 <= r < p:
        raise ValueError(f"block index {r} out of range for {p} blocks")
    base, rem = divmod(n, p)
    start = r * base + min(r, rem)
    return start, start + base + (r < rem)


def equal_cuts(n, p):
    """Cut positions ``(0, c_1, ..., n)`` of ``n`` cells split into ``p`` blocks as by
    :func:`split_extent` (the default of a :class:`ProcessGrid`)."""
    return tuple([split_extent(n, p, r)[0] for r in range(int(p))] + [int(n)])


def _check_cuts(cuts, n, p, axis):
    cuts = tuple(int(c) for c in cuts)
    if len(cuts) != p + 1 or cuts[0] != 0 or cuts[-1] != n or any(b <= a for a, b in zip(cuts, cuts[1:])):
        raise ValueError(f"cuts along {AXES[axis]} must be {p + 1} increasing cell indices from 0 to {n} "
                         f"(every block at least one cell), got {list(cuts)}")
    return cuts


class ProcessGrid:
    """A Cartesian grid of ``px*py*pz`` blocks, one per rank of ``comm``.

    Attributes: ``comm``, ``size``, ``rank``, ``dims`` (px, py, pz), ``coords`` (this rank's
    block), ``global_shape`` (nx, ny, nz), ``periodic`` (3 bools).
    ``dims`` is "auto" (see :func:`auto_dims`) or ``(px, py, pz)`` with product ``comm`` size.
    ``cuts`` (per axis, ``p + 1`` increasing cell indices from 0 to n) gives the blocks'
    extents: block ``c`` of an axis holds cells ``[cuts[c], cuts[c + 1])``. Default: the
    equal split of :func:`split_extent`; a load balancer passes its own (a rectilinear split).
    Construction is local (no communication); every rank must be given the same cuts.
    ``z_capacity``: the z planes (interior) that the population array of every block is
    allocated for (Subdomain.copy_cells), at least the widest block's; None: each block's own.
    A load balancer that moves z cuts within it keeps the kernels' layout (kernels.codegen).
    """

    def __init__(self, comm, global_shape, periodic, dims="auto", cuts=None, z_capacity=None):
        size, rank = (1, 0) if comm is None else (comm.Get_size(), comm.Get_rank())
        self._setup(comm, size, rank, global_shape, periodic, dims, cuts)
        self._set_capacity(z_capacity)

    def _set_capacity(self, z_capacity):
        widest = max(self.block_widths(2))
        if z_capacity is not None and not widest <= int(z_capacity) <= self.global_shape[2]:
            raise ValueError(f"z capacity {z_capacity} must lie between the widest block ({widest} planes) "
                             f"and the lattice's {self.global_shape[2]}")
        self.z_capacity = None if z_capacity is None else int(z_capacity)

    @classmethod
    def geometry(cls, size, rank, global_shape, periodic, dims="auto", cuts=None):
        """A grid seen from ``rank`` of ``size`` ranks, without a communicator.

        For geometry queries only (extents, neighbours, owners, subdomain shapes); a halo
        exchange that needs messages refuses it.
        """
        self = cls.__new__(cls)
        self._setup(None, int(size), int(rank), global_shape, periodic, dims, cuts)
        self._set_capacity(None)
        return self

    def _setup(self, comm, size, rank, global_shape, periodic, dims, cuts=None):
        self.comm, self.size, self.rank = comm, size, rank
        self.global_shape = _shape3(global_shape)
        self.periodic = _periodic3(periodic)
        if isinstance(dims, str):
            if dims != "auto":
                raise ValueError(f"process grid must be 'auto' or [px, py, pz], got {dims!r}")
            dims = auto_dims(size, self.global_shape, self.periodic)
        self.dims = _check_dims(dims, self.global_shape)
        if int(np.prod(self.dims)) != size:
            raise ValueError(f"process grid {list(self.dims)} has {int(np.prod(self.dims))} blocks "
                             f"but there are {size} ranks: px*py*pz must equal the number of ranks")
        if not 0 <= rank < size:
            raise ValueError(f"rank {rank} out of range for {size} ranks")
        if cuts is None:
            cuts = [equal_cuts(n, p) for n, p in zip(self.global_shape, self.dims)]
        if len(cuts) != 3:
            raise ValueError(f"cuts must be given for the 3 axes, got {len(cuts)}")
        self.cuts = tuple(_check_cuts(c, n, p, a) for a, (c, n, p) in
                          enumerate(zip(cuts, self.global_shape, self.dims)))
        self.coords = self.coords_of(rank)

    def __repr__(self):
        return (f"ProcessGrid(dims={self.dims}, rank={self.rank}/{self.size}, coords={self.coords}, "
                f"global_shape={self.global_shape}, periodic={self.periodic})")

    def rank_of(self, coords):
        """Rank of the block at ``coords`` (cx, cy, cz): ``(cx*py + cy)*pz + cz``."""
        cx, cy, cz = (int(c) for c in coords)
        _, py, pz = self.dims
        return (cx * py + cy) * pz + cz

    def coords_of(self, rank):
        """Block coordinates (cx, cy, cz) of ``rank``."""
        _, py, pz = self.dims
        rank = int(rank)
        return (rank // (py * pz), (rank // pz) % py, rank % pz)

    def extent(self, coords=None):
        """Global cell ranges ``((i0, i1), (j0, j1), (k0, k1))`` of a block (default: this rank's)."""
        coords = self.coords if coords is None else coords
        return tuple((cut[int(c)], cut[int(c) + 1]) for cut, c in zip(self.cuts, coords))

    def block_widths(self, axis):
        """Cells of each block along ``axis`` (from the cuts)."""
        c = self.cuts[axis]
        return [b - a for a, b in zip(c, c[1:])]

    def neighbour(self, offset, coords=None):
        """Rank of the block at ``coords + offset`` (offset in {-1, 0, 1}^3), or ``MPI.PROC_NULL``.

        Periodic axes wrap; with one block on a periodic axis a rank is its own neighbour.
        """
        coords = self.coords if coords is None else coords
        out = []
        for c, d, p, per in zip(coords, offset, self.dims, self.periodic):
            c = int(c) + int(d)
            if not 0 <= c < p:
                if not per:
                    return PROC_NULL
                c %= p
            out.append(c)
        return self.rank_of(out)

    def owner_of_cell(self, i, j, k):
        """Rank owning global cell (i, j, k); ValueError outside the domain."""
        cells = (i, j, k)
        for a in range(3):
            if not 0 <= int(cells[a]) < self.global_shape[a]:
                raise ValueError(f"cell {tuple(int(c) for c in cells)} outside the lattice {list(self.global_shape)}")
        return self.rank_of([int(np.searchsorted(cut, int(c), side="right")) - 1 for c, cut in zip(cells, self.cuts)])

    def owner_of_point(self, x, origin, dx):
        """Rank owning point ``x`` (shape (3,) or (N, 3)) of a lattice at ``origin`` with spacing ``dx``.

        Block b of an axis covers ``[origin + start_b*dx, origin + stop_b*dx)``: a point exactly on
        a block boundary belongs to the upper block, a point on the domain's upper face to the
        last block. Returns an int for one point, an int array for many; ValueError if a point
        lies outside the domain (or is NaN).
        """
        x = np.asarray(x, dtype=float)
        if x.shape[-1:] != (3,):
            raise ValueError(f"points must have shape (3,) or (N, 3), got {x.shape}")
        origin = np.broadcast_to(np.asarray(origin, dtype=float), (3,))
        dx = np.broadcast_to(np.asarray(dx, dtype=float), (3,))
        blocks = []
        for a in range(3):
            n, p = self.global_shape[a], self.dims[a]
            lower = origin[a] + np.array(self.cuts[a][:-1]) * dx[a]
            upper = origin[a] + n * dx[a]
            xa = x[..., a]
            bad = ~((xa >= origin[a]) & (xa <= upper))
            if np.any(bad):
                raise ValueError(f"point {x[bad][0] if x.ndim > 1 else x} outside the domain along {AXES[a]} "
                                 f"([{origin[a]}, {upper}])")
            blocks.append(np.searchsorted(lower, xa, side="right") - 1)
        _, py, pz = self.dims
        ranks = (blocks[0] * py + blocks[1]) * pz + blocks[2]
        return int(ranks) if ranks.ndim == 0 else ranks.astype(np.int64)


class Subdomain:
    """This rank's block of a :class:`ProcessGrid`, with one ghost layer on every side.

    Attributes: ``grid``, ``start``/``stop``/``shape`` (int arrays (3,), interior, global
    indices), ``ghost`` (= 1), ``ghosted_shape`` (tuple, ``shape + 2``), ``copy_cells`` (the
    cells a population copy is allocated for: the ghosted block with the grid's z capacity).
    Local index ``l`` of a ghosted array is global index ``start - 1 + l``. All calls are local.
    """

    ghost = 1

    def __init__(self, grid):
        self.grid = grid
        ext = grid.extent()
        self.start = np.array([e[0] for e in ext], dtype=np.int64)
        self.stop = np.array([e[1] for e in ext], dtype=np.int64)
        self.shape = self.stop - self.start
        self.ghosted_shape = tuple(int(n) + 2 * self.ghost for n in self.shape)
        nz = self.ghosted_shape[2] if grid.z_capacity is None else grid.z_capacity + 2 * self.ghost
        self.copy_cells = self.ghosted_shape[0] * self.ghosted_shape[1] * nz

    def __repr__(self):
        return f"Subdomain(start={self.start.tolist()}, shape={self.shape.tolist()}, rank={self.grid.rank})"

    def _full_shape(self, components):
        components = (components,) if np.ndim(components) == 0 else tuple(components)
        return tuple(int(c) for c in components) + self.ghosted_shape

    def empty(self, dtype=np.float64, components=()):
        """Uninitialised array of shape ``components + ghosted_shape``."""
        return np.empty(self._full_shape(components), dtype=dtype)

    def zeros(self, dtype=np.float64, components=()):
        """Zeroed array of shape ``components + ghosted_shape``."""
        return np.zeros(self._full_shape(components), dtype=dtype)

    def interior(self, arr):
        """View of the interior cells of a ghosted array (leading component axes kept)."""
        if tuple(arr.shape[-3:]) != self.ghosted_shape:
            raise ValueError(f"array of shape {arr.shape} does not end in the ghosted shape {self.ghosted_shape}")
        return arr[..., 1:-1, 1:-1, 1:-1]

    def global_indices(self, wrapped=False):
        """Global indices (3 1-D int arrays) of the ghosted box along x, y, z.

        Raw (``wrapped=False``): ``start-1 .. stop``, so ghosts outside the domain are -1 and n.
        Wrapped: periodic axes taken modulo n; non-periodic axes keep -1 and n.
        """
        out = []
        for a in range(3):
            idx = np.arange(self.start[a] - 1, self.stop[a] + 1, dtype=np.int64)
            if wrapped and self.grid.periodic[a]:
                idx %= self.grid.global_shape[a]
            out.append(idx)
        return tuple(out)

    def global_index_grids(self, wrapped=False):
        """Open (broadcastable) index grids of the ghosted box, as ``np.ix_`` of :meth:`global_indices`."""
        return np.ix_(*self.global_indices(wrapped))

    def global_slices(self):
        """Slices of this block's interior in a global ``(nx, ny, nz)`` array: ``G[s] = sub.interior(a)``."""
        return tuple(slice(int(a), int(b)) for a, b in zip(self.start, self.stop))
