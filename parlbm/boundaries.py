"""Walls, obstacles and open faces: flag and boundary-id fields and the link lists.

Boundary ids (int16 per cell): 0 none (fluid/gas), 1..6 the domain faces in FACES order,
7.. the scene's obstacles in order. Ghost cells outside the domain on non-periodic axes are
solid with the id of their face (at edges and corners: a velocity or pressure face wins, else
the lowest axis). Links are built once from the flags (lbmpy-style boundary handling).
"""
from __future__ import annotations

import numpy as np

from parlbm import geometry
from parlbm.kernels import boundary as kb
from parlbm.kernels.codegen import cell_strides
from parlbm.lattice import C, FACES, MIRROR, OPPOSITE

from parlbm.flags import FLUID, GAS, INTERFACE, PARTICLE, SOLID  # noqa: F401 (re-exported)
FIRST_OBSTACLE = 7
KINDS = {"no_slip": kb.NO_SLIP, "velocity": kb.VELOCITY, "free_slip": kb.FREE_SLIP,
         "pressure": kb.PRESSURE, "outflow": kb.OUTFLOW}
_PRIORITY = {"velocity": 2, "pressure": 2, "outflow": 1, "free_slip": 0, "no_slip": 0}


class BoundaryTable:
    """Per boundary id: link kind, wall velocity and pressure density (lattice units)."""

    def __init__(self, scene, units):
        n = FIRST_OBSTACLE + len(scene.obstacles)
        self.kind = np.zeros(n, dtype=np.int64)
        self.u = np.zeros((n, 3))
        self.rho = np.ones(n)
        self.names = ["", *FACES, *[o.name for o in scene.obstacles]]
        self.face_axis = np.full(n, -1, dtype=np.int64)
        self.face_inward = np.zeros(n, dtype=np.int64)
        for f, face in enumerate(FACES):
            b = f + 1
            spec = scene.boundary[face]
            self.face_axis[b] = f // 2
            self.face_inward[b] = 1 if f % 2 == 0 else -1
            if spec.type == "periodic":
                continue
            self.kind[b] = KINDS[spec.type]
            if spec.type == "velocity":
                self.u[b] = np.asarray(spec.value, dtype=float) * units.dt / units.dx
            elif spec.type == "pressure":
                self.rho[b] = units.density_from_pressure(float(spec.value))

    def has_open_faces(self) -> bool:
        """True when mass can cross a domain face (the same on every rank)."""
        return _has_open_faces(self)


def _has_open_faces(table) -> bool:
    """Faces mass can cross: pressure, outflow, velocity with a normal component."""
    for b in range(1, 7):
        k = table.kind[b]
        if k in (kb.PRESSURE, kb.OUTFLOW) or (k == kb.VELOCITY and table.u[b, table.face_axis[b]] != 0.0):
            return True
    return False


def build_flags(scene, units, sub):
    """flag (uint8) and bid (int16) on this rank's ghosted block, from the scene geometry.

    Local: each rank evaluates the global geometry on its own ghosted box, so ghost flags
    need no exchange.
    """
    shape = sub.ghosted_shape
    flag = np.full(shape, FLUID, dtype=np.uint8, order="F")  # x fastest, as the populations
    bid = np.zeros(shape, dtype=np.int16, order="F")
    raw = sub.global_indices(wrapped=False)
    wrapped = sub.global_indices(wrapped=True)
    n = sub.grid.global_shape
    dx = units.dx
    centres = [(wrapped[a] + 0.5) * dx for a in range(3)]
    X, Y, Z = np.ix_(*centres)
    up = int(np.argmax(np.abs(scene.domain.gravity))) if any(scene.domain.gravity) else 2
    for o, obst in enumerate(scene.obstacles):
        m = geometry.contains(obst.region, X, Y, Z, up_axis=up)
        flag[m] = SOLID
        bid[m] = FIRST_OBSTACLE + o
    # Domain faces: cells outside on non-periodic axes. Lower priority first, so the winner
    # is written last.
    order = sorted(range(6), key=lambda f: (_PRIORITY.get(scene.boundary[FACES[f]].type, 0), -f))
    for f in order:
        a = f // 2
        if sub.grid.periodic[a]:
            continue
        idx = raw[a]
        outside = (idx < 0) if f % 2 == 0 else (idx >= n[a])
        if not outside.any():
            continue
        sl = [slice(None)] * 3
        sl[a] = outside
        flag[tuple(sl)] = SOLID
        bid[tuple(sl)] = f + 1
    return flag, bid


def fluid_runs(flag, value=FLUID):
    """Runs of consecutive `value` cells along x (the contiguous axis) in the interior of a
    ghosted flag field. Returns (run_start, run_len): flat indices (x fastest) into the
    ghosted block and lengths (int64), ordered by (k, j, i).
    """
    nx, ny, nz = flag.shape
    m = np.zeros((nz, ny, nx + 1), dtype=np.int8)  # [k, j, i]: runs along the last axis
    m[1:-1, 1:-1, 1 : nx - 1] = (flag[1:-1, 1:-1, 1:-1] == value).transpose(2, 1, 0)
    d = np.diff(m, axis=2, prepend=0)
    sk, sj, si = np.nonzero(d == 1)
    ek, ej, ei = np.nonzero(d == -1)
    start = si + nx * (sj + ny * sk)
    return start.astype(np.int64), (ei - si).astype(np.int64)


def run_chunks(run_len, nchunks=64):
    """Boundaries [chunk[c], chunk[c+1]) of runs holding about equal numbers of cells, so
    that static thread scheduling over chunks is balanced whatever the geometry."""
    out = np.zeros(nchunks + 1, dtype=np.int64)
    return out[: kb.chunk_runs(run_len, nchunks, out)]


class Links:
    """Boundary links (fluid cell x, direction q pulled from the solid cell x - c_q)."""

    def __init__(self, flag, bid, table: BoundaryTable, reuse=None):
        """`reuse`: (links, shift): the Links of a block with the same x and y extents whose
        plane k + shift is this block's plane k (a z re-split); the links of the interior
        planes both blocks have are taken from it (they depend only on the static solids of
        the planes k - 1 .. k + 1, which both blocks flag alike), those of the others found
        in the flags. The same arrays as a build from the flags alone."""
        self.sx, self.sy, self.sz = cell_strides(flag.shape)
        self.shape = tuple(int(v) for v in flag.shape)
        # Every non-solid interior cell gets its links (gas cells too: a free surface may
        # reach them later; particle cells too: a particle moves on and leaves them fluid);
        # walls and obstacles are static, so the list is built once and does not depend on
        # where the particles are. fill and the forces skip the links of cells that are not
        # fluid or interface now.
        flat_flag = flag.ravel(order="F")
        nz = self.shape[2]
        self.off = (C[:, 0] * self.sx + C[:, 1] * self.sy + C[:, 2] * self.sz).astype(np.int64)
        flat_bid = bid.ravel(order="F")
        self.table = table
        # per link: cell x, direction q, boundary id; the links that are not no-slip grouped
        # by cell: those of cell c are g_x[g_cell_start[c]:g_cell_start[c + 1]] (still in
        # (cell, direction) order), with g_code = q + 32 kind + 256 bid, and for free-slip /
        # outflow links the source cell s = y + n and the mirrored direction (g_src, g_qs)
        kept = self._kept_planes(reuse)
        if kept is None:
            found = self._found(flat_flag, flat_bid, 1, nz - 1)
            (self.x, self.q, self.bid, self.g_x, self.g_code, self.g_src, self.g_qs) = found[:7]
            self.g_cell_start = np.concatenate([found[7], [found[3].size]]).astype(np.int64)
        else:  # cell order, then direction: the planes below the kept ones, those, the planes above
            old, shift, ka, kb_ = kept
            low, high = self._found(flat_flag, flat_bid, 1, ka), self._found(flat_flag, flat_bid, kb_, nz - 1)
            self._assemble(low, old, shift, ka, kb_, high)
        self.kind = table.kind[self.bid]
        # fill(): the no-slip links as runs of consecutive link cells per direction (a copy
        # each, kernels.boundary.fill_no_slip_runs), the other kinds per cell (fill_links).
        # The walls' runs first, then the obstacles': fill() takes the walls' within the rows'
        # spans of liquid (row_lo, row_hi) and the obstacles' whole, whose momentum exchange
        # (obstacle_forces_global) also reads the last step's copy, whose slots the cells
        # wetted since then would otherwise not have (a neighbour's halo values there).
        # The free-slip links with a source cell as runs too (kernels.boundary.fill_slip_runs:
        # a copy per run from the source cells' or the cells' own slots, no per-link indices);
        # fill_links then visits only the cells with other links (cell_other), and, with a
        # free surface, the interface cells (whose free-slip links exchange mass).
        if kept is None:
            ns, sl, self.cell_other = self._runs(self.x, self.q, self.kind, self.bid, self.g_x, self.g_code,
                                                 self.g_src, self.g_qs, self.g_cell_start)
        else:  # a run lies in one row: those of the kept planes are the last block's, shifted
            ns, sl, self.cell_other = self._runs_reused(low, old, shift, ka, kb_, high)
        (self.ns_q, self.ns_start, self.ns_len), self.ns_walls = ns  # [0, ns_walls): the walls'
        self.ns_chunk = run_chunks(self.ns_len)
        self.sl_q, self.sl_qs, self.sl_start, self.sl_len, self.sl_soff = sl
        self.sl_chunk = run_chunks(self.sl_len)
        # the link cells fill_links visits (a free surface sets them each step)
        self.cells = np.flatnonzero(self.cell_other).astype(np.int64)
        # the span [row_lo, row_hi) of the cells of each row along x (j + ny k) whose runs
        # fill() takes: all (a free surface sets each row's span of fluid and interface cells
        # each step, kernels.freesurface.runs_and_interface)
        nrows = self.shape[1] * self.shape[2]
        self.row_lo = np.zeros(nrows, np.int64)
        self.row_hi = np.full(nrows, np.iinfo(np.int64).max, np.int64)
        # The obstacles' links, obstacle by obstacle: those of obstacle o are
        # obstacle_links[obstacle_span[o]:obstacle_span[o + 1]] (indices into x), c_qb of each.
        nobst = len(table.kind) - FIRST_OBSTACLE
        by = np.flatnonzero(self.bid >= FIRST_OBSTACLE)
        by = by[np.argsort(self.bid[by], kind="stable")]
        self.obstacle_links = by.astype(np.int64)
        self.obstacle_span = np.searchsorted(self.bid[by], FIRST_OBSTACLE + np.arange(nobst + 1)).astype(np.int64)
        self.obstacle_c = C[OPPOSITE[self.q[by]]].astype(np.float64)
        self.obstacle_m = np.zeros(by.size)
        # Links through which mass can cross the domain boundary: those of the open faces.
        b = np.arange(len(table.kind))
        face = (b >= 1) & (b <= 6)
        axis = np.where(face, table.face_axis, 0)
        normal_u = table.u[b, axis] != 0.0
        open_bid = face & (((table.kind == kb.VELOCITY) & normal_u) | (table.kind == kb.PRESSURE)
                           | (table.kind == kb.OUTFLOW))
        self.open = (np.flatnonzero(open_bid[self.bid]) if open_bid.any() else np.zeros(0)).astype(np.int64)

    def _kept_planes(self, reuse):
        """(old links, shift, ka, kb): this block's interior planes ka <= k < kb are interior
        planes of the block of `reuse`; None without reuse, or without such planes."""
        if reuse is None:
            return None
        old, shift = reuse
        if old.shape[:2] != self.shape[:2]:
            return None
        ka, kb_ = max(1, 1 - shift), min(self.shape[2] - 1, old.shape[2] - 1 - shift)
        return (old, int(shift), ka, kb_) if ka < kb_ else None

    def _runs(self, x, q, kind, bid, g_x, g_code, g_src, g_qs, g_cell_start):
        """((no-slip runs [q, start, len], the walls' count), free-slip runs [q, qs, start,
        len, soff], cell_other) of these links (kernels.boundary.no_slip_runs, slip_runs)."""
        runs = [np.empty(x.size, np.int64) for _ in range(3)]
        nr, walls = kb.no_slip_runs(x, q, kind, bid, FIRST_OBSTACLE, *runs)
        sl = [np.empty(g_x.size, np.int64) for _ in range(5)]
        other = np.empty(g_cell_start.size - 1, np.uint8)
        ns_ = kb.slip_runs(g_x, g_code, g_src, g_qs, g_cell_start, *sl, other)
        return ([a[:nr].copy() for a in runs], int(walls)), [a[:ns_].copy() for a in sl], other

    def _runs_reused(self, low, old, shift, ka, kb_, high):
        """_runs of this block from those of the links found below plane ka and from kb on,
        and the runs of `old` in its planes ka + shift <= k < kb + shift, shifted: a run lies
        in one row of cells, so the kept planes' runs are the last block's. Merged group by
        group (no-slip: the walls' then the obstacles', each by direction; free slip: by
        direction; every group in cell order), which gives the arrays of _runs of all the
        links (the re-split's runs without a pass over the kept links)."""
        d = shift * self.sz
        x0, x1 = (ka + shift) * self.sz, (kb_ + shift) * self.sz  # the kept cells in the old block

        def part_runs(part):
            x, q, b, gx, gcode, gsrc, gqs, starts = part
            return self._runs(x, q, self.table.kind[b], b, gx, gcode, gsrc, gqs,
                              np.concatenate([starts, [gx.size]]).astype(np.int64))

        (lo_ns, lo_w), lo_sl, lo_other = part_runs(low)
        (hi_ns, hi_w), hi_sl, hi_other = part_runs(high)

        def merge(segments, at):
            # segments: (arrays, lo, hi, kept) with the runs lo <= r < hi sorted by direction
            # (arrays[0]) then start (arrays[at]); the kept one's clipped to x0 <= start < x1
            out = [[] for _ in segments[0][0]]
            for qq in range(19):
                for arrays, a, b, kept in segments:
                    qv = arrays[0][a:b]
                    g0, g1 = a + np.searchsorted(qv, qq, "left"), a + np.searchsorted(qv, qq, "right")
                    if kept:
                        st = arrays[at][g0:g1]
                        g0, g1 = g0 + np.searchsorted(st, x0), g0 + np.searchsorted(st, x1)
                    for i, v in enumerate(arrays):
                        out[i].append(v[g0:g1] - d if kept and i == at else v[g0:g1])
            return out

        old_ns = [old.ns_q, old.ns_start, old.ns_len]
        walls = merge([(lo_ns, 0, lo_w, False), (old_ns, 0, old.ns_walls, True), (hi_ns, 0, hi_w, False)], 1)
        obst = merge([(lo_ns, lo_w, lo_ns[0].size, False), (old_ns, old.ns_walls, old.ns_q.size, True),
                      (hi_ns, hi_w, hi_ns[0].size, False)], 1)
        ns = [np.concatenate(w + o).astype(np.int64) for w, o in zip(walls, obst)]
        old_sl = [old.sl_q, old.sl_qs, old.sl_start, old.sl_len, old.sl_soff]
        sl = [np.concatenate(v).astype(np.int64) for v in
              merge([(lo_sl, 0, lo_sl[0].size, False), (old_sl, 0, old.sl_q.size, True),
                     (hi_sl, 0, hi_sl[0].size, False)], 2)]
        glo, ghi = np.searchsorted(old.g_x, [x0, x1])
        clo, chi = np.searchsorted(old.g_cell_start[:-1], [glo, ghi])
        other = np.concatenate([lo_other, old.cell_other[clo:chi], hi_other])
        return (ns, sum(len(v) for v in walls[0])), sl, other

    def _found(self, flat_flag, flat_bid, k0, k1):
        """The per-link arrays (x, q, bid, g_x, g_code, g_src, g_qs, and the starts of the
        cells' groups in g_x) of the interior planes k0 <= k < k1, from the flags."""
        nx, ny, nz = self.shape
        counts = np.zeros(nz, np.int64)
        n = kb.solid_link_counts(flat_flag, nx, ny, nz, self.off, counts, k0, k1) if k0 < k1 else 0
        x, q, b, src, qs = (np.empty(n, np.int64) for _ in range(5))
        if n:
            kb.solid_links(flat_flag, nx, ny, nz, self.off, counts, x, q, k0, k1)  # cell order, then direction
            kb.link_bids(x, q, self.off, flat_bid, b)
        t = self.table
        kind = t.kind[b]
        ng = n - int((kind == kb.NO_SLIP).sum())
        g = [np.empty(ng, np.int64) for _ in range(4)]
        starts = np.empty(ng + 1, np.int64)
        ncell = kb.other_links(x, q, b, kind, self.off, np.array([self.sx, self.sy, self.sz]), t.face_axis,
                               t.face_inward, MIRROR, flat_flag, src, qs, *g, starts)
        return (x, q, b, *g, starts[:ncell])

    def _assemble(self, low, old, shift, ka, kb_, high):
        """The per-link arrays from the links `low` found below plane ka, those of `old` for
        this block's interior planes ka <= k < kb (its planes k + shift: the same links, their
        cells and source cells shifted by the planes), and `high` found from plane kb on:
        written once into arrays of the whole length (a re-split's copy of the kept planes'
        links is bandwidth-bound; shifted copies and then a concatenation took twice as long)."""
        d = shift * self.sz
        lo, hi = np.searchsorted(old.x, [(ka + shift) * self.sz, (kb_ + shift) * self.sz])
        glo, ghi = np.searchsorted(old.g_x, [(ka + shift) * self.sz, (kb_ + shift) * self.sz])
        clo, chi = np.searchsorted(old.g_cell_start[:-1], [glo, ghi])
        n0, n1 = low[0].size, low[0].size + (hi - lo)
        g0, g1 = low[3].size, low[3].size + (ghi - glo)
        n, ng = n1 + high[0].size, g1 + high[3].size
        kept = (old.x[lo:hi], old.q[lo:hi], old.bid[lo:hi], old.g_x[glo:ghi], old.g_code[glo:ghi],
                old.g_src[glo:ghi], old.g_qs[glo:ghi])
        out = []
        for i, a in enumerate(kept):
            size, (s0, s1) = (n, (n0, n1)) if i < 3 else (ng, (g0, g1))
            o = np.empty(size, np.int64)
            o[:s0] = low[i]
            if i in (0, 3):
                np.subtract(a, d, out=o[s0:s1])
            elif i == 5:
                kb.shift_cells(a, d, o[s0:s1])  # -1: no source cell
            else:
                o[s0:s1] = a
            o[s1:] = high[i]
            out.append(o)
        (self.x, self.q, self.bid, self.g_x, self.g_code, self.g_src, self.g_qs) = out
        starts = np.empty(low[7].size + (chi - clo) + high[7].size + 1, np.int64)
        c0, c1 = low[7].size, low[7].size + (chi - clo)
        starts[:c0] = low[7]
        np.subtract(old.g_cell_start[clo:chi], glo - g0, out=starts[c0:c1])
        np.add(high[7], g1, out=starts[c1:-1])
        starts[-1] = ng
        self.g_cell_start = starts

    def __len__(self):
        return int(self.x.size)

    def set_cells(self, cells):
        """The cells (indices into the per-cell groups of the non-no-slip links) that fill()
        visits from now on with fill_links: a free surface lists the wetted ones with links
        the runs do not take and the interface ones each step (with row_lo, row_hi: the
        spans of the rows the runs fill). Local."""
        self.cells = cells

    def fill(self, F, base, G, flag):
        """Write the solid slots of copy `base` (see kernels.boundary.fill_links); with a free
        surface attached (`attach_free_surface`), also the wall mass of the interface cells. Local."""
        nx = self.shape[0]
        kb.fill_no_slip_runs(F, base, G, self.ns_q, self.ns_start, self.ns_len, self.ns_chunk, self.off,
                             self.ns_walls, self.row_lo, self.row_hi, nx)
        flat_flag = flag.ravel(order="K")
        kb.fill_slip_runs(F, base, G, self.sl_q, self.sl_qs, self.sl_start, self.sl_len, self.sl_soff, self.sl_chunk,
                          self.off, flat_flag, self.row_lo, self.row_hi, nx)
        kb.fill_links(F, base, G, self.sx, self.sy, self.sz, self.cells, self.g_cell_start, self.g_x, self.g_code,
                      self.g_src, self.g_qs, self.table.u, self.table.rho, flat_flag, *self.fs_args)

    fs_args = (False, np.zeros(1), np.zeros(1), 1.0, 0.0, 0.0, 0.0)

    def attach_free_surface(self, wall_dm, phi, rho_gas, g):
        """From now on `fill` reconstructs gas-sourced free-slip links of interface cells and
        sets wall_dm (flat, per cell) from their wall links; phi (flat) is their fill."""
        self.fs_args = (True, wall_dm, phi, float(rho_gas), *(float(v) for v in g))
        # The free surface lists the wetted cells with links fill_links takes (not no-slip)
        # each step (runs_and_interface), by z-plane: those of plane k are
        # [plane_start[k], plane_start[k + 1]).
        self.cell_x = self.g_x[self.g_cell_start[:-1]]
        self.plane_start = np.searchsorted(self.cell_x, np.arange(self.shape[2] + 1) * self.sz).astype(np.int64)
        self.wet_buf = np.zeros(self.cell_x.size, dtype=np.int64)

    def inflow(self, F, base, G, flag) -> int:
        """Mass the next streaming brings in through open faces (velocity faces with a normal
        component, pressure, outflow), in units of 2^-kb.INFLOW_EXP lattice mass (an exact
        integer, see kb.open_link_flux); 0 without them. Local."""
        if self.open.size == 0:
            return 0
        hi, lo = kb.open_link_flux(F, base, G, self.sx, self.sy, self.sz, self.x, self.q, self.open,
                                   flag.ravel(order="K"))
        return (int(hi) << 26) + int(lo)

    def obstacle_forces_global(self, comm, F, base, G, flag):
        """Momentum-exchange force on each obstacle (lattice units), (n obstacles, 3), summed
        over all ranks exactly per link (diagnostics.exact_sum): the same bits on any
        decomposition. Collective."""
        from parlbm.diagnostics import exact_sum

        fs, rho_gas = self.fs_args[0], self.fs_args[3]
        kb.link_momentum(F, base, G, self.sx, self.sy, self.sz, self.x, self.q, self.obstacle_links,
                         flag.ravel(order="K"), fs, rho_gas, self.obstacle_m)
        out = np.zeros((len(self.obstacle_span) - 1, 3))
        for o in range(out.shape[0]):
            lo, hi = self.obstacle_span[o], self.obstacle_span[o + 1]
            for a in range(3):
                out[o, a] = exact_sum(comm, self.obstacle_m[lo:hi] * self.obstacle_c[lo:hi, a])
        return out

    def forces(self, F, base, G, flag, out):
        """Momentum-exchange force per boundary id (faces and obstacles; lattice units) into
        out (nbid, 3); with a free surface attached, relative to the gas pressure (see
        kernels.boundary.link_forces). Local."""
        fs, rho_gas = self.fs_args[0], self.fs_args[3]
        kb.link_forces(F, base, G, self.sx, self.sy, self.sz, self.x, self.q, self.bid, 1,
                       out.shape[0], flag.ravel(order="K"), fs, rho_gas, out)


def fill_fraction(scene, units, sub, samples: int = 4):
    """Liquid fraction of each cell of the ghosted block from the scene's [[fluid.fill]]
    regions: 1 inside, 0 outside, and for cells the region boundary crosses the fraction of
    samples^3 sub-cell points inside. Solid cells are left to the caller. Local.

    Without fill regions the whole domain is liquid (fraction 1 everywhere)."""
    regions = scene.fluid.fill
    if not regions:
        return np.ones(sub.ghosted_shape, order="F")
    wrapped = sub.global_indices(wrapped=True)
    dx = units.dx
    up = int(np.argmax(np.abs(scene.domain.gravity))) if any(scene.domain.gravity) else 2

    def inside(X, Y, Z):
        m = np.zeros(np.broadcast(X, Y, Z).shape, dtype=bool)
        for r in regions:
            m |= geometry.contains(r, X, Y, Z, up_axis=up)
        return m

    centres = [(wrapped[a] + 0.5) * dx for a in range(3)]
    X, Y, Z = np.ix_(*centres)
    centre_in = inside(X, Y, Z)
    frac = centre_in.astype(np.float64)
    # Cells whose neighbourhood is mixed may be cut by a region boundary: sample them.
    mixed = np.zeros_like(centre_in)
    for a in range(3):
        for s in (-1, 1):
            mixed |= centre_in != np.roll(centre_in, s, axis=a)
    idx = np.argwhere(mixed)
    if idx.size:
        t = (np.arange(samples) + 0.5) / samples - 0.5
        ox, oy, oz = (g.ravel() for g in np.meshgrid(t, t, t, indexing="ij"))
        cx = (wrapped[0][idx[:, 0]] + 0.5)[:, None] + ox[None, :]
        cy = (wrapped[1][idx[:, 1]] + 0.5)[:, None] + oy[None, :]
        cz = (wrapped[2][idx[:, 2]] + 0.5)[:, None] + oz[None, :]
        frac[idx[:, 0], idx[:, 1], idx[:, 2]] = inside(cx * dx, cy * dx, cz * dx).mean(axis=1)
    return np.asfortranarray(frac)


def liquid_depth(scene, units, sub):
    """Depth (in cells) of each ghosted cell below the top of the liquid in its column along
    gravity, from the fill regions' cell centres over the whole column (so every rank gets
    the same value whatever the decomposition). Zero where there is no liquid above. Local."""
    g = np.asarray(scene.domain.gravity, dtype=float)
    shape = sub.ghosted_shape
    if not g.any():
        return np.zeros(shape)
    a = int(np.argmax(np.abs(g)))
    down = np.sign(g[a])  # +1: gravity points to +axis a
    n = sub.grid.global_shape[a]
    wrapped = list(sub.global_indices(wrapped=True))
    raw_a = wrapped[a]
    col = np.arange(n)
    idx = list(wrapped)
    idx[a] = col
    dx = units.dx
    up = a
    X, Y, Z = np.ix_(*[(i + 0.5) * dx for i in idx])
    inside = np.zeros(np.broadcast(X, Y, Z).shape, dtype=bool)
    if scene.fluid.fill:
        for r in scene.fluid.fill:
            inside |= geometry.contains(r, X, Y, Z, up_axis=up)
    else:
        inside[...] = True
    liquid = np.moveaxis(inside, a, -1).astype(np.float64)
    if down < 0:  # gravity towards -axis: the top is the high end; count cells above
        above = np.cumsum(liquid[..., ::-1], axis=-1)[..., ::-1] - liquid
    else:
        above = np.cumsum(liquid, axis=-1) - liquid
    # Cell centres lie half a cell below the top of their liquid column (measured: the
    # interface cell of a tank at rest settles at rho = 1 + 3 g / 2).
    depth_col = above + 0.5 * liquid
    clipped = np.clip(raw_a, 0, n - 1)
    depth = np.take(depth_col, clipped, axis=-1)
    return np.moveaxis(depth, -1, a)
