"""Particle ownership by position (owner computes) and ghost particles. No physics here.

Particles are rows of a structured numpy array (any dtype) with a position field (3 floats,
SI, domain [origin, origin + n dx) per axis). The owner of a particle is the rank whose block
holds its position (:meth:`ProcessGrid.owner_of_point`).

* :meth:`Migrator.wrap` maps positions on periodic axes back into the domain.
* :meth:`Migrator.migrate` sends the records whose owner changed to the new owner (which
  must be a neighbouring block: particles move less than a block per call).
* :meth:`Migrator.ghosts` sends copies of the records within ``width`` of a block face to
  the neighbour behind that face (26 neighbours: faces, edges, corners), with the position
  shifted by the domain length where the neighbour lies across a periodic boundary; a rank
  that is its own neighbour (one block on a periodic axis) gets shifted copies of its own.
  ``width`` must not exceed any block's size along an axis with neighbours.
Messages are numpy byte buffers (Isend/Irecv); each call is collective over the grid's
communicator. A grid without a communicator (serial) works when every neighbour is itself.
"""
from __future__ import annotations

import itertools

import numpy as np
from mpi4py import MPI

from decomposition.halo import wait_yielding


OFFSETS = tuple(d for d in itertools.product((-1, 0, 1), repeat=3) if d != (0, 0, 0))
_INDEX = {d: n for n, d in enumerate(OFFSETS)}
TAG_MIGRATE_COUNT, TAG_MIGRATE, TAG_GHOST, TAG_RETURN = 7100, 7200, 7300, 7500


class Migrator:
    """Migration and ghost exchange of particle records on a :class:`ProcessGrid`."""

    def __init__(self, grid, dx, origin=(0.0, 0.0, 0.0), position="x"):
        self.grid, self.comm, self.pos = grid, grid.comm, position
        self.dx = float(dx)
        self.origin = np.asarray(origin, float)
        n = np.asarray(grid.global_shape)
        self.length = n * self.dx
        ext = grid.extent()
        self.lo = self.origin + np.array([e[0] for e in ext]) * self.dx
        self.hi = self.origin + np.array([e[1] for e in ext]) * self.dx
        # smallest block size per axis over all blocks (same on every rank)
        self.min_block = np.array([min(grid.block_widths(a)) for a in range(3)]) * self.dx
        # lower block boundaries per axis (m), for owners()
        self._lower = [self.origin[a] + np.array(grid.cuts[a][:-1]) * self.dx for a in range(3)]
        self._stride = np.array([grid.dims[1] * grid.dims[2], grid.dims[2], 1])
        self.links = []  # (offset, rank, shift)
        for d in OFFSETS:
            r = grid.neighbour(d)
            if r == MPI.PROC_NULL:
                continue
            shift = np.zeros(3)
            for a in range(3):
                c = grid.coords[a] + d[a]
                if c < 0:
                    shift[a] = self.length[a]
                elif c >= grid.dims[a]:
                    shift[a] = -self.length[a]
            self.links.append((d, int(r), shift))
        self.peers = sorted({r for _, r, _ in self.links if r != grid.rank})
        # the faces a ghost for each link must be near: bit 2a for the low face of axis a,
        # 2a + 1 for the high one (_ghost_plan); the links' shifts as one array
        self._need = np.array([sum(1 << (2 * a + (d[a] > 0)) for a in range(3) if d[a]) for d, _, _ in self.links],
                              np.int64)
        self._shifts = np.array([shift for _, _, shift in self.links], np.float64).reshape(-1, 3)
        self.bytes_sent = 0

    def wrap(self, x):
        """Positions x (N, 3) on periodic axes taken back into [origin, origin + L) in place."""
        for a in range(3):
            if self.grid.periodic[a]:
                xa = x[:, a]
                lo, L = self.origin[a], self.length[a]
                low, high = xa < lo, xa >= lo + L
                xa[low] += L
                xa[high] -= L
        return x

    def owners(self, x):
        """Owner rank of each position (clipped into the domain)."""
        r = np.zeros(len(x), np.int64)
        for a in range(3):
            if len(self._lower[a]) > 1:  # same rule as ProcessGrid.owner_of_point (clipped)
                b = np.searchsorted(self._lower[a], x[:, a], side="right") - 1
                r += np.maximum(b, 0) * self._stride[a]
        return r

    def _exchange(self, sends, dtype, tag):
        """sends: {(peer, tag): records}; returns the received record arrays (peers in order)."""
        comm = self.comm
        keys = list(sends)
        counts = {k: np.array([len(sends[k])], np.int64) for k in keys}
        rcount = {k: np.zeros(1, np.int64) for k in keys}
        reqs = [comm.Irecv([rcount[k], MPI.INT64_T], source=k[0], tag=k[1] + tag) for k in keys]
        reqs += [comm.Isend([counts[k], MPI.INT64_T], dest=k[0], tag=k[1] + tag) for k in keys]
        wait_yielding(reqs)
        recv = {k: np.empty(int(rcount[k][0]), dtype=dtype) for k in keys}
        reqs = [comm.Irecv([recv[k].view(np.uint8), MPI.BYTE], source=k[0], tag=k[1] + tag + 1000)
                for k in keys if len(recv[k])]
        reqs += [comm.Isend([np.ascontiguousarray(sends[k]).view(np.uint8), MPI.BYTE], dest=k[0],
                            tag=k[1] + tag + 1000) for k in keys if len(sends[k])]
        self.bytes_sent += sum(sends[k].nbytes for k in keys)
        wait_yielding(reqs)
        return [recv[k] for k in keys]

    def migrate(self, records, owners=None):
        """Send the records not owned here to their owners; returns (keep mask, arrivals).

        ``owners`` (optional): precomputed :meth:`owners` of the records. Collective.
        """
        me = self.grid.rank
        owners = self.owners(records[self.pos]) if owners is None else owners
        keep = owners == me
        if not self.peers:
            if not keep.all():
                raise RuntimeError("particle owner is another rank but this rank has no neighbours")
            return keep, records[:0]
        bad = ~keep & ~np.isin(owners, self.peers)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise RuntimeError(f"particle at {records[self.pos][i]} moved beyond the neighbouring blocks "
                               f"of rank {me} in one step (owner {owners[i]})")
        sends = {(p, 0): records[owners == p] for p in self.peers}
        got = self._exchange(sends, records.dtype, TAG_MIGRATE)
        return keep, (np.concatenate(got) if got else records[:0])

    def _ghost_plan(self, x, width):
        """(rows, masks): the rows of my particles within ``width`` of a face of my block, and
        for each of ``self.links`` the mask over those rows of the ones that go to it."""
        lim = np.where(np.asarray(self.grid.dims) > 1, self.min_block, self.length)
        if np.any(width > lim):
            raise ValueError(f"ghost width {width:g} m exceeds a block size {lim.min():g} m: use fewer ranks, "
                             "another process grid or smaller particles")
        code = ((x < self.lo + width) * np.array([1, 4, 16])).sum(1) + \
            ((x >= self.hi - width) * np.array([2, 8, 32])).sum(1)  # the faces each row is near
        rows = np.flatnonzero(code)
        masks = (code[rows][None, :] & self._need[:, None]) == self._need[:, None]  # (links, rows)
        return rows, masks

    def ghosts(self, x, width, pack):
        """Ghost records received from the neighbours (positions shifted across periodic faces).

        ``x``: positions (N, 3) of my particles; ``pack(rows)`` returns the records of those
        rows. Rows within ``width`` of my faces go to the neighbour behind each face, edge or
        corner. Collective.
        """
        rows, masks = self._ghost_plan(x, width)
        rec = pack(rows)
        local, sends = [], {}
        for (d, r, shift), m in zip(self.links, masks):
            g = rec[m]
            if np.any(shift):
                g[self.pos] += shift
            if r == self.grid.rank:
                local.append(g)
            else:
                # tag: the direction in which the receiver sees me
                sends[(r, _INDEX[tuple(-s for s in d)])] = g
        got = self._exchange_ghosts(sends, rec.dtype) if self.peers else []
        parts = local + got
        # the rank each ghost row came from (its owner), for return_sums
        recv_ranks = [r for _, r, _ in self.links if r != self.grid.rank]
        self.ghost_source = np.concatenate(
            [np.full(len(g), self.grid.rank, np.int64) for g in local]
            + [np.full(len(g), r, np.int64) for g, r in zip(got, recv_ranks)]) if parts else np.zeros(0, np.int64)
        return np.concatenate(parts) if parts else rec[:0]

    def self_ghosts(self, x, width):
        """Without neighbours (one rank, periodic axes): the ghosts that :meth:`ghosts` would
        return, as (rows (g,) of my particles, shifts (g, 3) of their positions), in the same
        order, without packing records. Local."""
        if self.peers:
            raise RuntimeError("self_ghosts is for a rank without neighbours: use ghosts()")
        rows, masks = self._ghost_plan(x, width)
        link, at = np.nonzero(masks)  # link by link, rows in order
        take = rows[at]
        self.ghost_source = np.full(len(take), self.grid.rank, np.int64)
        return take, self._shifts[link]

    def return_sums(self, owned_ids, owned_rows, owned_terms, ghost_ids, ghost_rows, ghost_terms):
        """Per-particle sums of terms accumulated on the owners and on their ghosts (the
        coupling's hydrodynamic force and torque: one term per fluid link of a particle).

        ``owned_ids`` (n,): my particles' ids; ``owned_rows`` (t,) and ``owned_terms`` (t, m), 2-D
        also when t = 0:
        terms on my particles (rows into owned_ids; a row may repeat). ``ghost_ids`` (g,): the
        ids of the rows of the last :meth:`ghosts` call; ``ghost_rows`` (u,) and
        ``ghost_terms`` (u, m): terms on those ghosts. Returns (n, m): for each owned particle
        the sum of all its terms on every rank. Each term is rounded to 2^-52 of the largest
        term's magnitude over all ranks (per column) and the terms are added as integers, so
        the sums have the same bits whatever the decomposition and the order. Collective.
        """
        owned_ids = np.asarray(owned_ids, np.int64)
        owned_terms = np.asarray(owned_terms, np.float64)
        ghost_terms = np.asarray(ghost_terms, np.float64)
        if owned_terms.ndim != 2 or ghost_terms.ndim != 2 or owned_terms.shape[1] != ghost_terms.shape[1]:
            raise ValueError(f"terms must be 2-D arrays (t, m) with the same m, got {owned_terms.shape} and "
                             f"{ghost_terms.shape}")
        m = owned_terms.shape[1]
        if len(ghost_ids) != len(self.ghost_source):
            raise ValueError(f"{len(ghost_ids)} ghost ids given, the last ghosts() returned {len(self.ghost_source)}")
        local_max = np.zeros(m)
        for v in (owned_terms, ghost_terms):
            if len(v):
                local_max = np.maximum(local_max, np.abs(v).max(axis=0))
        vmax = local_max.copy()
        if self.comm is not None:
            wait_yielding([self.comm.Iallreduce(local_max, vmax, op=MPI.MAX)])
        if not np.all(np.isfinite(vmax)):
            raise FloatingPointError("return_sums: a term is not finite")
        exp = np.array([52 - int(np.frexp(v)[1]) if v > 0 else 0 for v in vmax])
        rec_dtype = np.dtype([("id", np.int64), ("q", np.int64, (m,))])

        def quantise(ids, v):
            r = np.empty(len(ids), rec_dtype)
            r["id"] = ids
            r["q"] = np.rint(np.ldexp(v, exp)).astype(np.int64)
            return r

        ghost_rows = np.asarray(ghost_rows, np.int64)
        back = quantise(np.asarray(ghost_ids, np.int64)[ghost_rows], ghost_terms)
        source = self.ghost_source[ghost_rows]  # each ghost term goes back to its particle's owner
        me = self.grid.rank
        parts = [quantise(owned_ids[np.asarray(owned_rows, np.int64)], owned_terms), back[source == me]]
        if self.peers:
            parts += self._exchange({(p, 0): back[source == p] for p in self.peers}, rec_dtype, TAG_RETURN)
        allr = np.concatenate(parts)
        order = np.argsort(owned_ids, kind="stable")
        sorted_ids = owned_ids[order]
        pos = np.searchsorted(sorted_ids, allr["id"])
        if len(allr) and (np.any(pos >= len(owned_ids))
                          or np.any(sorted_ids[np.minimum(pos, len(owned_ids) - 1)] != allr["id"])):
            raise ValueError("return_sums: a term's particle is not owned by the rank its ghost came from")
        rows = order[pos]
        hi = allr["q"] >> 26
        lo = allr["q"] - (hi << 26)
        hs = np.zeros((len(owned_ids), m), np.int64)
        ls = np.zeros((len(owned_ids), m), np.int64)
        np.add.at(hs, rows, hi)  # integers: exact in any order
        np.add.at(ls, rows, lo)
        return np.ldexp(hs.astype(np.float64), 26 - exp) + np.ldexp(ls.astype(np.float64), -exp)

    def _exchange_ghosts(self, sends, dtype):
        """Like _exchange, but the receiver posts one receive per link (source, tag of the link)."""
        recv_keys = [(r, _INDEX[d]) for d, r, _ in self.links if r != self.grid.rank]
        comm = self.comm
        counts = {k: np.array([len(v)], np.int64) for k, v in sends.items()}
        rcount = {k: np.zeros(1, np.int64) for k in recv_keys}
        reqs = [comm.Irecv([rcount[k], MPI.INT64_T], source=k[0], tag=TAG_GHOST + k[1]) for k in recv_keys]
        reqs += [comm.Isend([counts[k], MPI.INT64_T], dest=k[0], tag=TAG_GHOST + k[1]) for k in sends]
        wait_yielding(reqs)
        recv = {k: np.empty(int(rcount[k][0]), dtype=dtype) for k in recv_keys}
        reqs = [comm.Irecv([recv[k].view(np.uint8), MPI.BYTE], source=k[0], tag=TAG_GHOST + 100 + k[1])
                for k in recv_keys if len(recv[k])]
        reqs += [comm.Isend([np.ascontiguousarray(v).view(np.uint8), MPI.BYTE], dest=k[0], tag=TAG_GHOST + 100 + k[1])
                 for k, v in sends.items() if len(v)]
        self.bytes_sent += sum(v.nbytes for v in sends.values())
        wait_yielding(reqs)
        return [recv[k] for k in recv_keys]
