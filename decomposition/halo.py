"""Ghost-layer exchange (owner -> ghost copy) and reverse accumulation (ghost -> owner add).

A field has shape ``components + ghosted_shape`` (``components`` may be empty). Messages go to
the 26 neighbours at offsets d in {-1, 0, 1}^3 \\ {0}. The message for offset d carries the
region adjacent to side d (interior range along the axes where d[a] == 0) and lands on the
receiver's side -d. Its tag is the index in :data:`OFFSETS` of -d, the direction in which the
receiver sees the sender, so the two messages between a pair of ranks that are each other's
left and right neighbour (two blocks on a periodic axis) cannot be mixed up.
"""
from __future__ import annotations

import itertools

import os
import time

import numba
import numpy as np
from mpi4py import MPI

OFFSETS = tuple(d for d in itertools.product((-1, 0, 1), repeat=3) if d != (0, 0, 0))
"""The 26 neighbour offsets: 6 faces, 12 edges, 8 corners (itertools.product order)."""
_INDEX = {d: n for n, d in enumerate(OFFSETS)}


def selected_components(stencil, d):
    """Components q that cross side d: ``c_q[a] == d[a]`` for every axis a with ``d[a] != 0``."""
    c, d = np.asarray(stencil), np.asarray(d)
    return np.flatnonzero(np.all((c == d) | (d == 0), axis=1))


def _runs(qs):
    """Consecutive runs of sorted component indices as (q0, q1, m0): comps q0:q1 at buffer rows m0.."""
    runs, m = [], 0
    for _, grp in itertools.groupby(enumerate(int(q) for q in qs), key=lambda t: t[1] - t[0]):
        grp = [q for _, q in grp]
        runs.append((grp[0], grp[-1] + 1, m))
        m += len(grp)
    return runs


def _region(shape, side, ghost):
    """Slices of the layer on ``side`` of a ghosted box: ghost layer or first interior layer."""
    out = []
    for n, s in zip(shape, side):
        if s == 0:
            out.append(slice(1, n + 1))
        elif ghost:
            out.append(slice(0, 1) if s < 0 else slice(n + 1, n + 2))
        else:
            out.append(slice(1, 2) if s < 0 else slice(n, n + 1))
    return tuple(out)


SPIN_ONLY = False
"""Whether waits poll with sched_yield alone (set_wait_policy): when every rank has cores of
its own. A sleep lasts at least ~60 us (the kernel's timer slack), and a free-surface step
waits at up to eight exchanges."""


def set_wait_policy(comm, threads: int = 1) -> bool:
    """Let wait_yielding poll without sleeping when the ranks of this node times `threads`
    fit its cores (this process's CPU affinity), else nap (more ranks than cores: a rank that
    polls steals the core of the rank it waits for). The same choice on every rank of a node.
    Returns it. Collective."""
    global SPIN_ONLY
    node = comm.Split_type(MPI.COMM_TYPE_SHARED)
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 1
    fits = node.Get_size() * max(1, int(threads)) <= cores
    SPIN_ONLY = bool(node.allreduce(fits, op=MPI.LAND))
    node.Free()
    return SPIN_ONLY


def wait_yielding(requests, spins: int = 50, nap: float = 2e-5, statuses=None):
    """MPI.Request.Waitall that gives the core away while it waits: polls with sched_yield,
    after `spins` of them short sleeps (unless SPIN_ONLY). Costs a few microseconds when
    messages are already there. `statuses`: MPI.Status objects, one per request, filled."""
    n = 0
    while not MPI.Request.Testall(requests, statuses):
        n += 1
        if n < spins or SPIN_ONLY:
            os.sched_yield()
        else:
            time.sleep(nap)


def finish_counts(requests, buffers):
    """Wait for `requests` (the receives first, one per buffer of `buffers`, then the sends)
    and return how many elements each receive brought (its buffer's dtype). Costs what
    wait_yielding does."""
    statuses = [MPI.Status() for _ in requests]
    wait_yielding(requests, statuses=statuses)
    return [st.Get_count(MPI.BYTE) // buf.itemsize for buf, st in zip(buffers, statuses)]


class HaloExchange:
    """Ghost exchange of one field ``arr`` (shape ``components + subdomain.ghosted_shape``).

    ``stencil`` (int array (Q, 3) of lattice velocities c_q) makes arr's first axis q and
    sends, for offset d, only :func:`selected_components` (for D3Q19: 5 per face, 1 per edge,
    none per corner). Without it every component is sent. Buffers and array views are made
    once here, as views of ``arr`` (which must stay the same object; C-contiguous is
    simplest).

    * :meth:`exchange` (= :meth:`start` + :meth:`finish`): every ghost cell whose source
      exists (neighbour not ``PROC_NULL``) gets, in the components of its message, the value of
      the interior cell it copies (periodic images included). Other ghost values are untouched.
    * :meth:`reverse`: ghost values are added to the interior cells they are images of, then
      those ghosts are set to zero. The additions into one cell follow the order of the ghost
      sides in :data:`OFFSETS`, whether the ghost is this rank's or a neighbour's, so the sums
      have the same bits on any decomposition. The region of my ghost side d goes to ``neighbour(d)``
      with the components selected for d (those moving out of my block through side d; in
      stencil mode these differ from the components the forward exchange writes there).
      Ghosts without an owner (``PROC_NULL`` side) are untouched.

    A neighbour that is this rank (one block on a periodic axis) is served by direct copies.
    ``tag_offset`` shifts all tags, for fields exchanged concurrently on one communicator.
    """

    def __init__(self, subdomain, arr, stencil=None, *, tag_offset=0):
        grid, gshape = subdomain.grid, subdomain.ghosted_shape
        if tuple(arr.shape[-3:]) != gshape:
            raise ValueError(f"field of shape {arr.shape} does not end in the ghosted shape {gshape}")
        a = arr.reshape((-1,) + gshape)
        if not np.may_share_memory(a, arr):
            raise ValueError("the field's component axes cannot be merged without a copy: "
                             "pass a C-contiguous array (e.g. from Subdomain.empty)")
        ncomp = a.shape[0]
        if stencil is not None:
            stencil = np.asarray(stencil, dtype=np.int64)
            if arr.ndim != 4 or stencil.shape != (ncomp, 3):
                raise ValueError(f"with a stencil of shape {stencil.shape} the field must have shape "
                                 f"(Q, nx+2, ny+2, nz+2) with Q = {len(stencil)}, got {arr.shape}")
        self.arr, self.subdomain, self.comm = arr, subdomain, grid.comm
        shape, me = subdomain.shape, grid.rank
        self._send, self._recv = [], []          # (peer, tag, byte buffer)
        self._pack = {"fwd": [], "rev": []}      # (buffer view, field view): copy field -> buffer
        self._unpack = {"fwd": []}               # (field view, buffer view): assign
        self._local = {"fwd": []}                # (dst field view, src field view) for self-neighbours
        rev_adds = []                            # (index of ghost side d, interior view, ghost or buffer view)
        self._zero = []                          # ghost views cleared by reverse()
        self.nbytes = 0                          # bytes sent over MPI per exchange
        for d in OFFSETS:
            qs = np.arange(ncomp) if stencil is None else selected_components(stencil, d)
            dest, source = grid.neighbour(d), grid.neighbour(tuple(-s for s in d))
            if len(qs) == 0 or (dest == MPI.PROC_NULL and source == MPI.PROC_NULL):
                continue
            md = tuple(-s for s in d)
            inner_d, ghost_d = _region(shape, d, False), _region(shape, d, True)
            inner_md, ghost_md = _region(shape, md, False), _region(shape, md, True)
            runs = [(slice(q0, q1), slice(m0, m0 + q1 - q0)) for q0, q1, m0 in _runs(qs)]
            tag = tag_offset + _INDEX[md]
            if dest == me:  # then source == me too: one block on every periodic axis crossed
                for qsl, _ in runs:
                    self._local["fwd"].append((a[(qsl,) + ghost_md], a[(qsl,) + inner_d]))
                    rev_adds.append((_INDEX[d], a[(qsl,) + inner_md], a[(qsl,) + ghost_d]))
                    self._zero.append(a[(qsl,) + ghost_d])
                continue
            if self.comm is None:
                raise ValueError("this process grid has no communicator (ProcessGrid.geometry): "
                                 "it cannot exchange with other ranks")
            bshape = (len(qs),) + tuple(1 if s else int(n) for n, s in zip(shape, d))
            if dest != MPI.PROC_NULL:
                buf = np.empty(bshape, dtype=arr.dtype)
                self._send.append((dest, tag, buf.reshape(-1).view(np.uint8)))
                self.nbytes += buf.nbytes
                for qsl, msl in runs:
                    self._pack["fwd"].append((buf[msl], a[(qsl,) + inner_d]))
                    self._pack["rev"].append((buf[msl], a[(qsl,) + ghost_d]))
                    self._zero.append(a[(qsl,) + ghost_d])
            if source != MPI.PROC_NULL:
                buf = np.empty(bshape, dtype=arr.dtype)
                self._recv.append((source, tag, buf.reshape(-1).view(np.uint8)))
                for qsl, msl in runs:
                    self._unpack["fwd"].append((a[(qsl,) + ghost_md], buf[msl]))
                    rev_adds.append((_INDEX[d], a[(qsl,) + inner_md], buf[msl]))
        # reverse() adds in the order of the ghost side d the values come from, whether that
        # ghost is this rank's (a periodic image) or a neighbour's: the same order, so the same
        # bits, on any decomposition
        self._rev_adds = [(dst, src) for _, dst, src in sorted(rev_adds, key=lambda t: t[0])]
        self._requests = None

    def _post(self, mode):
        if self._requests is not None:
            raise RuntimeError("HaloExchange.start() called twice without finish()")
        reqs = [self.comm.Irecv([buf, MPI.BYTE], source=src, tag=tag) for src, tag, buf in self._recv]
        for dst, src in self._pack[mode]:
            np.copyto(dst, src)
        reqs += [self.comm.Isend([buf, MPI.BYTE], dest=dst, tag=tag) for dst, tag, buf in self._send]
        self._requests = reqs

    def _wait(self):
        if self._requests is None:
            raise RuntimeError("HaloExchange.finish() called without start()")
        if self._requests:
            # Poll and yield instead of a blocking Waitall: with more ranks than cores (a laptop
            # or CI running 3 ranks on 2 cores) a spinning wait steals the CPU from the rank
            # it waits for (measured: 138 s instead of 4 s for a 3-rank free-surface test).
            wait_yielding(self._requests)
        self._requests = None

    def start(self, local=True):
        """Begin the exchange: post receives, pack and send the boundary layers, do self copies
        (``local`` False: leave the ghosts whose source is this block to the caller, e.g.
        kernels that write the periodic images themselves).

        Until :meth:`finish`, do not write the interior boundary layer or read the ghosts.
        Collective over the grid's communicator (every rank of the grid must call it).
        """
        self._post("fwd")
        if local:
            for dst, src in self._local["fwd"]:
                np.copyto(dst, src)

    def finish(self):
        """Wait for the messages of :meth:`start` and unpack them into the ghost layer.

        Collective over the grid's communicator.
        """
        self._wait()
        for dst, src in self._unpack["fwd"]:
            np.copyto(dst, src)

    def copy_local(self):
        """The ghosts whose source is this block (periodic images on an axis with one block):
        what start() does besides the messages (for a SelectedHalo that sends those)."""
        for dst, src in self._local["fwd"]:
            np.copyto(dst, src)

    def exchange(self):
        """``start()`` then ``finish()``. Collective over the grid's communicator."""
        self.start()
        self.finish()

    def reverse(self):
        """Add ghost values to the interior cells they are images of, then zero those ghosts.

        Blocking. Collective over the grid's communicator.
        """
        self._post("rev")
        self._wait()
        for dst, src in self._rev_adds:  # in ghost-side order, local images and messages alike
            np.add(dst, src, out=dst)
        for view in self._zero:
            view[...] = 0


def _flat_cells(gshape, region):
    """Flat indices (x fastest) of the cells of `region` (slices of the ghosted box), x
    fastest then y then z: the order both sides of a message walk their regions in."""
    i, j, k = (np.arange(s.start, s.stop, dtype=np.int64) for s in region)
    nx, ny = int(gshape[0]), int(gshape[1])
    return (i[:, None, None] + nx * (j[None, :, None] + ny * k[None, None, :])).ravel(order="F")


@numba.njit(cache=True)
def _pack_selected(field, base, stride, comps, cells, flag, table, buf):
    """Components `comps` (field[base + c * stride + x]) of the cells x of `cells` whose flag
    passes `table`, cell by cell, into buf; returns the values written."""
    n = 0
    for t in range(cells.shape[0]):
        x = cells[t]
        if table[flag[x]]:
            for c in range(comps.shape[0]):
                buf[n] = field[base + comps[c] * stride + x]
                n += 1
    return n


@numba.njit(cache=True)
def _unpack_selected(field, base, stride, comps, cells, flag, table, buf):
    """_pack_selected's inverse on the receiving side (its ghost cells, its flags)."""
    n = 0
    for t in range(cells.shape[0]):
        x = cells[t]
        if table[flag[x]]:
            for c in range(comps.shape[0]):
                field[base + comps[c] * stride + x] = buf[n]
                n += 1
    return n


@numba.njit(cache=True)
def _copy_selected(field, base, stride, comps, src, dst, flag, table):
    """field[base + c * stride + dst[t]] = field[base + c * stride + src[t]] for c in comps,
    where the flag of src[t] passes `table`."""
    for t in range(src.shape[0]):
        if table[flag[src[t]]]:
            for c in range(comps.shape[0]):
                o = base + comps[c] * stride
                field[o + dst[t]] = field[o + src[t]]


class SelectedHalo:
    """Ghost exchange with the other ranks of a flat field with components (value of
    component c of flat cell x at ``field[base + c * stride + x]``; cells of the ghosted
    block, x fastest) that sends, of each side's layer, only the cells whose flag passes
    ``table`` (uint8, 256 entries: send a cell of flag f when table[f]). The receiver unpacks
    into its ghost cells whose flag passes: the flags of its ghost layer must be the sender's
    flags of those cells when it finishes (the flags travelled first, or the selection does
    not change under what happened to them since). The ghosts of the other cells keep what
    they held: only for fields whose readers never read them (the free surface's
    populations of gas cells, moments of non-liquid cells). Neighbours that are this rank (a
    periodic axis with one block) get the same cells copied in start(); ``local=False``
    leaves them to the caller (e.g. HaloExchange.copy_local, or kernels that write them).

    ``stencil`` (Q, 3) selects per side the components that cross it (HaloExchange's rule);
    ``ncomp`` without it: all. ``base`` may change between exchanges (``start(base)``: the
    population copy of the step). A message's size is checked against the receiver's count
    of passing ghosts (a RuntimeError names the side)."""

    CHECKPOINT_COVERAGE = {"_base": "scratch of one exchange (the copy of the step)",
                           "_requests": "scratch of one exchange"}

    def __init__(self, subdomain, field, stride, flag, table, *, stencil=None, ncomp=None, tag_offset=0,
                 local=True):
        grid, gshape = subdomain.grid, subdomain.ghosted_shape
        self.comm, self.field, self.stride = grid.comm, field, int(stride)
        self.flag, self.table = flag, np.ascontiguousarray(table, dtype=np.uint8)
        if self.table.shape != (256,):
            raise ValueError("table: 256 entries, one per flag value")
        shape, me = subdomain.shape, grid.rank
        self._send, self._recv = [], []  # (peer, tag, comps, cells, buffer)
        self._local = []  # (comps, source cells, ghost cells) of the images within the block
        for d in OFFSETS:
            qs = (np.arange(int(ncomp)) if stencil is None else selected_components(stencil, d)).astype(np.int64)
            dest, source = grid.neighbour(d), grid.neighbour(tuple(-s for s in d))
            md = tuple(-s for s in d)
            if len(qs) and dest == me and local:
                self._local.append((qs, _flat_cells(gshape, _region(shape, d, False)),
                                    _flat_cells(gshape, _region(shape, md, True))))
            if len(qs) == 0 or dest == me:
                continue
            tag = tag_offset + _INDEX[md]
            size = len(qs) * int(np.prod([1 if s else int(n) for n, s in zip(shape, d)]))
            if dest != MPI.PROC_NULL:
                cells = _flat_cells(gshape, _region(shape, d, False))
                self._send.append((dest, tag, qs, cells, np.empty(size, field.dtype)))
            if source != MPI.PROC_NULL:
                cells = _flat_cells(gshape, _region(shape, md, True))
                self._recv.append((source, tag, qs, cells, np.empty(size, field.dtype)))
        self._requests, self._base = None, 0

    @property
    def active(self):
        """Whether there is anything to exchange (messages or images within the block)."""
        return bool(self._send or self._recv or self._local)

    def start(self, base=0):
        """Post the receives, pack and send the selected cells of the boundary layers."""
        if self._requests is not None:
            raise RuntimeError("SelectedHalo.start() called twice without finish()")
        self._base = int(base)
        reqs = [self.comm.Irecv(buf, source=src, tag=tag) for src, tag, _, _, buf in self._recv]
        for dst, tag, qs, cells, buf in self._send:
            n = _pack_selected(self.field, self._base, self.stride, qs, cells, self.flag, self.table, buf)
            reqs.append(self.comm.Isend(buf[:n], dest=dst, tag=tag))
        for qs, src, dst in self._local:
            _copy_selected(self.field, self._base, self.stride, qs, src, dst, self.flag, self.table)
        self._requests = reqs

    def finish(self):
        """Wait for the messages and unpack them into the ghosts whose flag passes."""
        if self._requests is None:
            raise RuntimeError("SelectedHalo.finish() called without start()")
        reqs, self._requests = self._requests, None
        if not reqs:
            return
        counts = finish_counts(reqs, [r[-1] for r in self._recv])
        for (src, tag, qs, cells, buf), got in zip(self._recv, counts):
            n = _unpack_selected(self.field, self._base, self.stride, qs, cells, self.flag, self.table, buf)
            if n != got:
                raise RuntimeError(f"SelectedHalo: {got} values came from rank {src} (tag {tag}), "
                                   f"its {n} selected ghosts here expected as many: the flags differ")
