"""Move a run's state from one process grid to another in memory (a load balancer's re-split).

The state is a registry ``{name: (kind, data)}`` (see parlbm.checkpoint for the kinds):

``"field"``
    ``data``: ``components + (lx, ly, lz)``, this rank's interior block on the old grid. Each
    rank sends the overlap of its old block with every other rank's new block to that rank
    (one Alltoallv of bytes for all the fields) and copies the overlap with its own new block
    in place; it returns its new interior block.
``"particles"``
    ``data``: ``{column: array}``. With a position column (``position``, shape (N, 3)) every
    row goes to the rank that owns its position on the new grid (``owners``); without one
    (per-rank books) every rank gets all the rows, as from a checkpoint. Rows come back
    sorted by ``id``.
``"global"``
    unchanged.

Both grids must have the same communicator, global shape, periodicity and dims (a
rectilinear re-split moves only the cuts). Collective.
"""
from __future__ import annotations

import numpy as np
from mpi4py import MPI


def _overlap(a, b):
    """Intersection of two extents ((i0, i1), (j0, j1), (k0, k1)), or None."""
    box = tuple((max(x0, y0), min(x1, y1)) for (x0, x1), (y0, y1) in zip(a, b))
    return box if all(lo < hi for lo, hi in box) else None


def _local(box, ext):
    """Slices of `box` (global) inside a block of extent `ext`."""
    return tuple(slice(lo - e0, hi - e0) for (lo, hi), (e0, _) in zip(box, ext))


def _alltoallv(comm, parts, recv_counts):
    """parts[r]: bytes (uint8 array) for rank r; recv_counts[r]: bytes from rank r. Returns
    the received uint8 arrays by source rank."""
    size = comm.Get_size()
    scount = np.array([len(p) for p in parts], np.int64)
    rcount = np.asarray(recv_counts, np.int64)
    # Alltoallv takes int counts and displacements: above 2 GiB on any rank, point to point
    if comm.allreduce(bool(max(scount.sum(), rcount.sum()) >= 2**31), op=MPI.LOR):
        return _point_to_point(comm, parts, rcount)
    sdisp = np.concatenate([[0], np.cumsum(scount)[:-1]])
    rdisp = np.concatenate([[0], np.cumsum(rcount)[:-1]])
    sbuf = np.concatenate(parts) if scount.sum() else np.zeros(1, np.uint8)
    rbuf = np.empty(max(int(rcount.sum()), 1), np.uint8)
    comm.Alltoallv([sbuf, (scount.astype(np.int32), sdisp.astype(np.int32)), MPI.BYTE],
                   [rbuf, (rcount.astype(np.int32), rdisp.astype(np.int32)), MPI.BYTE])
    return [rbuf[int(rdisp[r]):int(rdisp[r] + rcount[r])] for r in range(size)]


CHUNK = 1 << 30  # bytes per message of _point_to_point


def _point_to_point(comm, parts, rcount):
    """_alltoallv's result by Isend / Irecv in messages of at most CHUNK bytes."""
    me = comm.Get_rank()
    out = [np.empty(int(n), np.uint8) for n in rcount]
    out[me][:] = parts[me]
    reqs = []
    for r in range(comm.Get_size()):
        if r == me:
            continue
        for k, lo in enumerate(range(0, int(rcount[r]), CHUNK)):
            reqs.append(comm.Irecv([out[r][lo:lo + CHUNK], MPI.BYTE], source=r, tag=900 + k))
        for k, lo in enumerate(range(0, len(parts[r]), CHUNK)):
            reqs.append(comm.Isend([parts[r][lo:lo + CHUNK], MPI.BYTE], dest=r, tag=900 + k))
    MPI.Request.Waitall(reqs)
    return out


def _x_fastest(ncomp):
    """The axis order of an array [components..., i, j, k] stored x fastest (the lattice's
    cell numbering): components, then k, j, i. Its own inverse."""
    return tuple(range(ncomp)) + (ncomp + 2, ncomp + 1, ncomp)


def redistribute_fields(comm, fields, old_grid, new_grid):
    """{name: block on the old grid} -> {name: block on the new grid} (new arrays, stored x
    fastest like the lattice's fields: the copies then run along memory). The components and
    dtype of a name must be the same on every rank. Collective."""
    size, me = comm.Get_size(), comm.Get_rank()
    names = sorted(fields)
    old_ext = [old_grid.extent(old_grid.coords_of(r)) for r in range(size)]
    new_ext = [new_grid.extent(new_grid.coords_of(r)) for r in range(size)]
    meta = {n: (np.asarray(fields[n]).shape[:-3], np.asarray(fields[n]).dtype) for n in names}
    parts = []
    for r in range(size):
        box = _overlap(old_ext[me], new_ext[r])
        chunks = []
        if box is not None and r != me:  # what stays on this rank is copied below, not sent
            sl = _local(box, old_ext[me])
            for n in names:
                a = np.asarray(fields[n])[(Ellipsis,) + sl].transpose(_x_fastest(len(meta[n][0])))
                chunks.append(np.ascontiguousarray(a).reshape(-1).view(np.uint8))
        parts.append(np.concatenate(chunks) if chunks else np.zeros(0, np.uint8))
    recv_counts, boxes = [], []
    for r in range(size):
        box = _overlap(old_ext[r], new_ext[me])
        boxes.append(box)
        cells = 0 if box is None or r == me else int(np.prod([hi - lo for lo, hi in box]))
        recv_counts.append(sum(cells * int(np.prod(meta[n][0], dtype=np.int64)) * meta[n][1].itemsize
                               for n in names))
    got = _alltoallv(comm, parts, recv_counts)
    my_shape = tuple(hi - lo for lo, hi in new_ext[me])
    out = {n: np.empty(meta[n][0] + my_shape[::-1], meta[n][1]).transpose(_x_fastest(len(meta[n][0])))
           for n in names}
    if boxes[me] is not None:  # the overlap of the old and the new block: one copy
        src, dst = _local(boxes[me], old_ext[me]), _local(boxes[me], new_ext[me])
        for n in names:
            out[n][(Ellipsis,) + dst] = np.asarray(fields[n])[(Ellipsis,) + src]
    for r in range(size):
        box = boxes[r]
        if box is None or r == me:
            continue
        sl = _local(box, new_ext[me])
        bshape = tuple(hi - lo for lo, hi in box)
        off = 0
        for n in names:
            comps, dt = meta[n]
            nbytes = int(np.prod(comps + bshape, dtype=np.int64)) * dt.itemsize
            out[n][(Ellipsis,) + sl] = (got[r][off:off + nbytes].view(dt).reshape(comps + bshape[::-1])
                                        .transpose(_x_fastest(len(comps))))
            off += nbytes
    return out


def shift_planes(comm, F, base, spare, ncomp, stride, plane, old_z, new_z, new_base=None):
    """Move a field stored z slowest from the old z slabs to the new ones within its buffer
    `F` (a z re-split whose blocks keep their x and y extents and the allocation): component
    c of this rank's block is F[base + c stride:], one ghost plane, then its interior planes
    of `plane` elements each; on the new block it is F[new_base + c stride:] (None: `base`).
    `spare`: the offset of an equal region of F that may be overwritten (the other population
    copy), which takes the planes from the other ranks while they travel. `old_z`, `new_z`:
    every rank's interior z extent (global (lo, hi)) before and after. When new_base - base is
    the shift of the block's first plane (new_z - old_z of this rank, in planes), the planes
    the rank keeps are where the new block wants them and do not move: only the planes that
    change hands are copied. Ghost planes are left as they are (the caller exchanges them).
    The messages go from F to F (MPI vector types over the components). Collective."""
    from decomposition.halo import wait_yielding

    new_base = base if new_base is None else int(new_base)
    size, me = comm.Get_size(), comm.Get_rank()
    (o0, o1), (n0, n1) = old_z[me], new_z[me]
    elem = {np.dtype(np.float64): MPI.DOUBLE, np.dtype(np.float32): MPI.FLOAT}[F.dtype]
    types, reqs, got = [], [], []
    for r in range(size):  # planes of the other ranks' old blocks that come here
        lo, hi = max(old_z[r][0], n0), min(old_z[r][1], n1)
        if r == me or lo >= hi:
            continue
        t = elem.Create_vector(ncomp, (hi - lo) * plane, stride).Commit()
        types.append(t)
        at = spare + (lo - n0 + 1) * plane
        reqs.append(comm.Irecv([F[at:], 1, t], source=r, tag=950))
        got.append((lo, hi))
    for r in range(size):  # planes of this rank's old block that go to other ranks
        lo, hi = max(o0, new_z[r][0]), min(o1, new_z[r][1])
        if r == me or lo >= hi:
            continue
        t = elem.Create_vector(ncomp, (hi - lo) * plane, stride).Commit()
        types.append(t)
        reqs.append(comm.Isend([F[base + (lo - o0 + 1) * plane:], 1, t], dest=r, tag=950))
    if reqs:
        wait_yielding(reqs)
    for t in types:
        t.Free()
    lo, hi = max(o0, n0), min(o1, n1)
    if lo < hi and new_base + (lo - n0 + 1) * plane != base + (lo - o0 + 1) * plane:  # the planes that stay
        if new_base != base:
            raise ValueError("shift_planes: a new base other than the old one must keep the planes in place")
        for c in range(ncomp):
            at = base + c * stride
            _move(F, at + (lo - n0 + 1) * plane, at + (lo - o0 + 1) * plane, (hi - lo) * plane)
    # from the spare copy to their places; where the two ranges meet (the block's copy moved
    # towards the spare one), the components are taken from the near end first
    order = range(ncomp) if new_base < spare else reversed(range(ncomp))
    for lo, hi in got:
        for c in order:
            d, n = (lo - n0 + 1) * plane + c * stride, (hi - lo) * plane
            F[new_base + d:new_base + d + n] = F[spare + d:spare + d + n]


def _move(F, dst, src, n):
    """F[dst:dst + n] = F[src:src + n] for overlapping ranges (memmove), in pieces that do
    not overlap."""
    step = abs(dst - src)
    if step == 0:
        return
    pieces = range(0, n, step) if dst < src else reversed(range(0, n, step))
    for k in pieces:
        m = min(step, n - k)
        F[dst + k:dst + k + m] = F[src + k:src + k + m]


def _records(cols):
    """{column: array} -> structured array (columns in sorted order)."""
    names = sorted(cols)
    n = len(cols["id"])
    dt = np.dtype([(k, np.asarray(cols[k]).dtype, np.asarray(cols[k]).shape[1:]) for k in names])
    rec = np.empty(n, dt)
    for k in names:
        rec[k] = cols[k]
    return rec


def redistribute_particles(comm, cols, owners=None, position="x"):
    """One particle entry: the rows whose new owner is this rank (or all rows, without a
    position column or `owners`), sorted by id, as {column: array}. Collective."""
    rec = _records(cols)
    size = comm.Get_size()
    if owners is None or position not in cols or np.asarray(cols[position]).shape[1:] != (3,):
        allr = np.concatenate(comm.allgather(rec))
    else:
        dest = np.asarray(owners(rec[position]), np.int64) if len(rec) else np.zeros(0, np.int64)
        order = np.argsort(dest, kind="stable")
        counts = np.bincount(dest, minlength=size).astype(np.int64)
        rcounts = np.empty(size, np.int64)
        comm.Alltoall([counts, MPI.INT64_T], [rcounts, MPI.INT64_T])
        send = np.ascontiguousarray(rec[order]).view(np.uint8).reshape(-1)
        isz = rec.dtype.itemsize
        bounds = np.concatenate([[0], np.cumsum(counts)]) * isz
        parts = [send[bounds[r]:bounds[r + 1]] for r in range(size)]
        got = _alltoallv(comm, parts, rcounts * isz)
        allr = np.concatenate([g.view(rec.dtype) for g in got]) if len(got) else rec[:0]
    allr = allr[np.argsort(allr["id"], kind="stable")]
    return {k: allr[k].copy() for k in rec.dtype.names}


def redistribute(comm, state, old_grid, new_grid, owners=None, position="x"):
    """The registry `state` of this rank on `old_grid` -> this rank's registry on
    `new_grid` (see the module docstring). `owners(positions (N, 3)) -> ranks` on the new
    grid routes particle rows. Collective."""
    fields = {n: d for n, (k, d) in state.items() if k == "field"}
    moved = redistribute_fields(comm, fields, old_grid, new_grid) if fields else {}
    out = {}
    for name in sorted(state):  # every rank has the same names (the same phases)
        kind, data = state[name]
        if kind == "field":
            out[name] = (kind, moved[name])
        elif kind == "particles":
            out[name] = (kind, redistribute_particles(comm, data, owners, position))
        else:
            out[name] = (kind, np.array(data, copy=True))
    return out
