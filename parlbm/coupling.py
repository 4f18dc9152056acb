"""Fluid-particle coupling on one rank's block: particles as moving solids of the lattice
(Ladd 1994, with Wen et al. 2014's Galilean-invariant momentum exchange), covered and
uncovered cells with their mass book, lubrication corrections. Kernels: parlbm.kernels.coupling.

The order of work in a coupled time step (lattice units, dt = 1):

  1. fluid: stream-collide, swap (copy `parity` now holds the new post-collision populations);
  2. `Coupling.map(...)` with the particle state after the last DEM update: flags and particle
     ids of the ghosted block, the covered cells give their mass and momentum to the
     particles, the uncovered cells are refilled, the moving links are built. Collective (a
     halo exchange of the refill densities). When it returns True the flags changed on this
     rank: call `fluid.rebuild_runs()` (the wall links keep the particle cells' links);
  3. fluid: `prepare()` (population halo exchange, wall links), then `Coupling.fill()`
     (moving links; it must come after the exchange, which would overwrite ghost slots);
  4. `Coupling.forces()`: hydrodynamic force and torque on each particle for this step (in a
     run: `forces_fixed()` summed over the ranks, then `corrected`);
  5. DEM sub-steps with that force (parlbm.phases.CouplingPhase composes all this).

The map must come after the swap and before the halo exchange: the uncovered cells refilled
in the interior reach the neighbours' ghosts through that exchange, and the covered cells'
populations are read before fill overwrites their slots.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from decomposition.halo import HaloExchange
from parlbm.flags import FLUID, PARTICLE
from parlbm.kernels import coupling as kc
from parlbm.kernels import dem as kd
from parlbm.lattice import Q

REFILL = {"equilibrium": kc.REFILL_EQUILIBRIUM, "neq": kc.REFILL_NEQ}

# Lubrication thresholds (lattice units). Below a gap of about one cell the lattice no longer
# resolves the film between two surfaces; Nguyen & Ladd (2002, Phys. Rev. E 66, 046708) add
# the analytic normal force less its value at a cut-off gap of 2/3 of a cell. H_MIN bounds the
# 1/h singularity (the DEM contact takes over at h = 0).
LUB_H_C = 2.0 / 3.0
LUB_H_MIN = 0.01
# The correction is held over a time step: its coefficient is capped at LUB_CAP times the
# reduced mass per step (kernels.coupling.lubrication_pairs), where an explicit damper is still
# stable without overshoot.
LUB_CAP = 0.5


class Coupling:
    """Particles on the lattice of one block of `fluid` (parlbm.fluid.Fluid: F, flag, shape,
    G, parity, sub). `shapes`: the parlbm.particles.ShapeTable of the particles (component
    offsets and radii of unit volume-equivalent radius).

    Options: `refill` "equilibrium" (default) or "neq" (kernels.coupling.refill);
    `galilean` the Wen et al. momentum exchange (True) or the plain one; `impulse` adds the
    momentum of the covered and uncovered cells to the force; `rho_wall` the density of the
    moving bounce-back term (the reference density 1, as the fluid's moving walls).

    State read by the caller after a map: `pid` (flat particle index per cell, -1 none),
    `n_cells` / `cells` (particle cells), `n_links`, and the mass book (`book_*`).
    """

    def __init__(self, fluid, shapes, refill="equilibrium", galilean=True, impulse=True, rho_wall=1.0):
        self.fluid = fluid
        self.shapes = shapes
        self.refill_mode = REFILL[refill]
        self.galilean = bool(galilean)
        self.impulse = bool(impulse)
        self.rho_wall = float(rho_wall)
        sub = fluid.sub
        self.dims = np.array(fluid.shape, dtype=np.int64)
        self.G = int(fluid.G)
        self.GS = int(fluid.GS)  # F's copy stride (codegen.layout)
        self.lo = (np.asarray(sub.start, dtype=np.float64) - 1.0)
        grid = sub.grid
        self.period = np.array([float(n) if p else 0.0 for n, p in zip(grid.global_shape, grid.periodic)])
        self.global_shape = np.array(grid.global_shape, dtype=np.int64)
        self.flag_flat = fluid.flag.ravel(order="K")
        if not np.shares_memory(self.flag_flat, fluid.flag):
            raise ValueError("the fluid's flag field must be stored x fastest (Fortran order)")
        G = self.G
        self.pid = np.full(G, -1, dtype=np.int32)
        self.stamp = np.zeros(G, dtype=np.int32)  # kernels.coupling.map_cells (int32: half the cache lines)
        self.mark = np.zeros(G, dtype=np.int32)  # kernels.coupling.touch_cells: cells whose links are made again
        self.mark_epoch = 0
        self.epoch = 0
        self.cells = np.zeros(64, dtype=np.int64)
        self.n_cells = 0
        self._new = np.zeros(64, dtype=np.int64)
        self.surf = np.zeros(64, dtype=np.int64)  # the particle cells that can have links
        self.surf_r = np.zeros((64, 3))  # their centres relative to their particle's centre
        self.tcell = np.zeros(G, dtype=np.int32)  # index of a surface cell in surf (kernels.coupling.map_cells)
        self.n_surf = 0
        self._own = np.zeros(64, dtype=np.int64)  # the particle cells whose particle changed
        self._touched = np.zeros(64, dtype=np.int64)  # scratch of touch_cells
        self._cov = np.zeros(64, dtype=np.int64)
        self._cov_p = np.zeros(64, dtype=np.int64)
        self._unc = np.zeros(64, dtype=np.int64)
        self._unc_p = np.zeros(64, dtype=np.int64)
        self.n_cov = self.n_unc = 0
        # the component spheres and their images (components)
        self._cen, self._crad, self._cpar = np.zeros((16, 3)), np.zeros(16), np.zeros(16, dtype=np.int64)
        self._cfirst, self._cloc = np.zeros(16, dtype=np.int64), np.zeros(16, dtype=np.int64)
        self._img_c, self._img_r, self._img_p = np.zeros((16, 3)), np.zeros(16), np.zeros(16, dtype=np.int64)
        self._img_o = np.zeros((16, 3))
        self._alloc_links(256)
        self.n_links = 0
        self.links_built = self.links_updated = 0  # maps that built all links, that made those of some cells
        self._links_valid = False
        # refill densities: a scalar ghosted field (x fastest, as F) with its halo
        nx, ny, nz = (int(v) for v in self.dims)
        self.rho_flat = np.zeros(G)
        self._rho_view = self.rho_flat.reshape((1, nz, ny, nx)).transpose(0, 3, 2, 1)
        self.halo_rho = HaloExchange(sub, self._rho_view)
        self._alone = sub.grid.size == 1  # the only rank: its halo exchanges are copies within the block
        self.np = 0
        self.ids = None
        self.px = np.zeros((0, 3))
        self.pv = np.zeros((0, 3))
        self.pw = np.zeros((0, 3))
        self._alloc_particles(0)
        # mass book (lattice mass; this rank, interior cells): per-cell values of the last map
        # and fill, in their fixed order, and running totals
        self.cov_mass = np.zeros(64)
        self.unc_mass = np.zeros(64)
        self.book_covered = 0.0    # fluid mass handed to particles by covered cells, since the start
        self.book_uncovered = 0.0  # fluid mass created in uncovered cells
        self.book_links = 0.0      # fluid mass the moving links brought in
        self.book_links_fixed = 0  # the same in units of 2^-kernels.coupling.MASS_EXP (exact over ranks)
        self.book_cells_fixed = 0  # uncovered minus covered cells' mass, in the same units (exact over ranks)
        self.pending_fixed = 0  # of book_links_fixed: the last fill's links of fluid cells, not yet streamed
        self._cov_f = np.zeros(64, dtype=np.uint8)
        # free surface (attach_free_surface): off, the kernels get one-element stand-ins
        self.fs = False
        self.fs_mass = np.zeros(1)
        self.fs_phi = np.zeros(1)
        self.rho_ref = 0.0  # the pressure (as a density) the links' force is relative to

    def attach_free_surface(self, mass, phi, rho_gas):
        """From now on the particles move through a free surface (parlbm.freesurface): `mass`,
        `phi` the flat tracked mass and fill of the ghosted block, `rho_gas` the gas density.
        Covered interface and gas cells give what they hold, uncovered cells become gas,
        interface or fluid (kernels.coupling.classify_uncovered), links of gas cells carry
        nothing and forces are relative to the gas pressure. The caller exchanges flags, mass
        and fill after each map and rebuilds the free surface's runs and lists. Local."""
        self.fs = True
        self.fs_mass, self.fs_phi = mass, phi
        self.rho_ref = float(rho_gas)

    # -- set-up ------------------------------------------------------------------------
    def _alloc_particles(self, n):
        self.np = n
        self.force = np.zeros((n, 3))
        self.torque = np.zeros((n, 3))
        self.imp_force = np.zeros((n, 3))
        self.imp_torque = np.zeros((n, 3))
        # the same in fixed point (kernels.coupling._acc_add): rank-invariant sums
        self.acc_link = np.zeros((n, 2 * kc.NC), dtype=np.int64)
        self.acc_t = np.zeros((numba.get_num_threads(), n, 2 * kc.NC), dtype=np.int64)  # one per span of links
        self.acc_imp = np.zeros((n, 2 * kc.NC), dtype=np.int64)

    def components(self, positions, orientations, shape_ids, radii):
        """The particles' component spheres (kernels.dem.component_positions), and those and
        their periodic images that meet the ghosted block (kernels.coupling.component_images),
        all in lattice units: ((centres (m, 3), radii (m,), parent index (m,)) in particle
        order then component order, (shifted centres, radii, parents, offsets from the
        parent's centre) of the images in component order). Views of scratch arrays kept
        until the next call."""
        sh = self.shapes
        shape_ids = np.asarray(shape_ids, dtype=np.int64)
        px = np.ascontiguousarray(positions, dtype=np.float64).reshape(-1, 3)
        n = len(px)
        m = int(sh.count[shape_ids].sum())
        self._cfirst = self._grow(self._cfirst, n + 1)
        self._cloc = self._grow(self._cloc, m)
        self._cen = self._grow(self._cen, m)
        self._crad = self._grow(self._crad, m)
        self._cpar = self._grow(self._cpar, m)
        kd.component_index(n, shape_ids, sh.first, sh.count, self._cfirst, self._cpar, self._cloc)
        kd.component_positions(n, px, np.ascontiguousarray(orientations, dtype=np.float64).reshape(-1, 4),
                               np.ascontiguousarray(radii, dtype=np.float64), shape_ids, sh.first, sh.off, sh.rad,
                               self._cfirst, self._cen, self._crad)
        k = 27 * m
        self._img_c = self._grow(self._img_c, k)
        self._img_r = self._grow(self._img_r, k)
        self._img_p = self._grow(self._img_p, k)
        self._img_o = self._grow(self._img_o, k)
        k = kc.component_images(self._cen, self._crad, self._cpar, m, px, self.period, self.lo, self.dims,
                                self._img_c, self._img_r, self._img_p, self._img_o)
        return ((self._cen[:m], self._crad[:m], self._cpar[:m]),
                (self._img_c[:k], self._img_r[:k], self._img_p[:k], self._img_o[:k]))

    @staticmethod
    def _renumber(old_ids, new_ids):
        """Row in new_ids of each row of old_ids (-1: gone)."""
        order = np.argsort(new_ids, kind="stable")
        pos = np.clip(np.searchsorted(new_ids[order], old_ids), 0, max(len(new_ids) - 1, 0))
        found = (len(new_ids) > 0) & (new_ids[order][pos] == old_ids) if len(new_ids) else np.zeros(len(old_ids), bool)
        return np.where(found, order[pos], -1).astype(np.int64)

    @staticmethod
    def _grow(arr, n, keep=0):
        """arr, or a larger zeroed array (at least n rows) holding its first `keep` rows."""
        if arr.shape[0] >= n:
            return arr
        out = np.zeros((max(int(n), 2 * arr.shape[0]),) + arr.shape[1:], dtype=arr.dtype)
        out[:keep] = arr[:keep]
        return out

    # -- each step ---------------------------------------------------------------------
    def map(self, positions, orientations, velocities, omegas, shape_ids, radii, particle_ids=None) -> bool:
        """Put the particles (rows 0..n-1: this rank's owned particles and ghost copies, all
        that can reach the ghosted block) on the lattice: positions (n, 3) of the centres in
        lattice units of the global grid (on periodic axes any image: they are wrapped here),
        orientations (n, 4) quaternions (w, x, y, z), velocities and angular velocities (n, 3)
        in lattice units, shape_ids (n,) into the ShapeTable, radii (n,) volume-equivalent
        radii in cells. Periodic images are made here. `particle_ids` (n,) unique ids: when the
        rows are not in the order of the previous map (DEM migration), the cells a particle
        uncovered find its new row by id (without ids the rows must keep their order).

        Updates fluid.flag (PARTICLE / FLUID), `pid`, the covered cells' transfer, the refill of
        the uncovered cells (copy `parity`), the moving links. Must run after the swap and
        before fluid.prepare. Collective (halo exchange of the refill densities). Returns True
        when the flags of this block changed: the caller then calls fluid.rebuild()."""
        fl = self.fluid
        n = len(radii)
        if n != self.np:
            self._alloc_particles(n)
        self.px = np.ascontiguousarray(positions, dtype=np.float64).reshape(n, 3)
        self.pv = np.ascontiguousarray(velocities, dtype=np.float64).reshape(n, 3)
        self.pw = np.ascontiguousarray(omegas, dtype=np.float64).reshape(n, 3)
        prev_ids = self.ids
        self.ids = None if particle_ids is None else np.asarray(particle_ids, dtype=np.int64)
        self.comp, (cx, cr, cp, co) = self.components(positions, orientations, shape_ids, radii)
        bound = int(np.sum((np.floor(2.0 * cr) + 2.0) ** 3)) + 1
        self._new = self._grow(self._new, bound)
        self.surf = self._grow(self.surf, bound)
        self.surf_r = self._grow(self.surf_r, bound)
        self._own = self._grow(self._own, bound)
        self._cov = self._grow(self._cov, bound)
        self._cov_p = self._grow(self._cov_p, bound)
        self._cov_f = self._grow(self._cov_f, bound)
        self._unc = self._grow(self._unc, self.n_cells + 1)
        self._unc_p = self._grow(self._unc_p, self.n_cells + 1)
        self.epoch += 1
        if self.epoch >= 2 ** 31 - 1:  # the stamps' range: no cell holds the new epoch or its negative
            self.stamp[:] = 0
            self.epoch = 1
        n_new, self.n_surf, n_cov, n_unc, n_own = kc.map_cells(
            cx, cr, cp, co, self.lo, self.dims, self.flag_flat, self.pid, self.stamp, self.epoch, self.cells,
            self.n_cells, self._new, self.surf, self.surf_r, self.tcell, self._cov, self._cov_p, self._unc,
            self._unc_p, self.fs, self._cov_f, self._own)
        self.cells, self._new = self._new, self.cells
        self.n_cells, self.n_cov, self.n_unc = n_new, n_cov, n_unc
        if n_unc and prev_ids is not None and self.ids is not None and not np.array_equal(prev_ids, self.ids):
            self._unc_p[:n_unc] = self._renumber(prev_ids, self.ids)[self._unc_p[:n_unc]]
        base = fl.parity * Q * self.GS
        # covered cells: mass to the book, momentum to the particles
        self.imp_force[:] = 0.0
        self.imp_torque[:] = 0.0
        self.acc_imp[:] = 0
        self.cov_mass = self._grow(self.cov_mass, n_cov)
        kc.covered_transfer(fl.F, base, self.GS, self.dims, self.lo, self.period, self._cov, self._cov_p, n_cov,
                            self.px, self.cov_mass, self.imp_force, self.imp_torque, self.acc_imp, self.fs, self._cov_f,
                            self.fs_mass, self.fs_phi)
        if self.fs:
            kc.classify_uncovered(self.dims, self._unc, n_unc, self.flag_flat, self.stamp, self.epoch, self.fs_phi)
        # uncovered cells: neighbour densities, their ghosts, refill
        kc.neighbour_density(fl.F, base, self.GS, self.dims, self._unc, n_unc, self.flag_flat, self.stamp,
                             self.epoch, self.rho_flat)
        if n_unc or not self._alone:  # alone, a map without uncovered cells reads no ghost
            self.halo_rho.exchange()
        self.unc_mass = self._grow(self.unc_mass, n_unc)
        kc.refill(fl.F, base, self.GS, self.dims, self.lo, self.period, self._unc, self._unc_p, n_unc,
                  self.flag_flat, self.stamp, self.epoch, self.rho_flat, self.px, self.pv, self.pw,
                  self.refill_mode, self.unc_mass, self.imp_force, self.imp_torque, self.acc_imp, self.fs,
                  self.fs_mass, self.fs_phi)
        if fl.wrap.any():  # the kernels write the other cells' periodic images (Fluid.kernel_wrap)
            kc.wrap_images(fl.F, base, self.GS, self.dims, fl.wrap, self._unc, n_unc)
        self.book_covered += float(np.sum(self.cov_mass[:n_cov]))
        self.book_uncovered += float(np.sum(self.unc_mass[:n_unc]))
        scale = 2.0 ** kc.MASS_EXP  # each cell's mass rounded: a sum over ranks in any order is exact
        with np.errstate(invalid="ignore"):  # NaN in a run blowing up (the stability check stops it)
            self.book_cells_fixed += int(np.rint(self.unc_mass[:n_unc] * scale).astype(np.int64).sum()) - \
                int(np.rint(self.cov_mass[:n_cov] * scale).astype(np.int64).sum())
        # links: those of the cells next to a cell that changed its flag or particle are made
        # again (kernels.coupling.touch_cells, add_links, merge_links), the others kept; all of
        # them at the first map and when many cells changed (a build from the surface cells is
        # cheaper)
        changed = n_cov + n_unc + n_own
        if not self._links_valid or 19 * changed > self.n_surf:
            self._update_links((self.surf[:self.n_surf],), all_links=True)
            self.links_built += 1
            self._links_valid = True
        elif changed:
            self._update_links((self._cov[:n_cov], self._unc[:n_unc], self._own[:n_own]))
            self.links_updated += 1
        return n_cov + n_unc > 0

    def _alloc_links(self, cap, mcap=64):
        self.link_x = np.zeros(cap, dtype=np.int64)  # the moving links (kernels.coupling.add_links)
        self.link_q = np.zeros(cap, dtype=np.int8)
        self._other_x, self._other_q = np.zeros(cap, np.int64), np.zeros(cap, np.int8)  # swapped with link_*
        self._new_x, self._new_q = np.zeros(64, np.int64), np.zeros(64, np.int8)  # the links of touched cells
        self.miss_y = np.zeros(mcap, dtype=np.int64)  # the missing faces
        self.miss_q = np.zeros(mcap, dtype=np.int8)
        self.n_miss = 0

    def _update_links(self, seeds, all_links=False):
        """Make again the links and missing faces of the cells `seeds` (arrays of flat cells)
        and their neighbours, keeping the others (all_links: none kept), all in the order of
        their fluid cells (kernels.coupling.touch_cells, add_links, merge_links). Local."""
        seeds = np.concatenate(seeds) if len(seeds) > 1 else seeds[0]
        if all_links:
            self.n_links = self.n_miss = 0
        while True:  # a list too short for the touched cells: mark again with a longer one
            self.mark_epoch += 1
            if self.mark_epoch >= 2 ** 31 - 1:
                self.mark[:] = 0
                self.mark_epoch = 1
            nt, kept_miss = kc.touch_cells(seeds, len(seeds), self.dims, self.mark, self.mark_epoch, self._touched,
                                           self.miss_y, self.miss_q, self.n_miss)
            if nt <= self._touched.shape[0]:
                break
            self._touched = self._grow(self._touched, nt)
        touched = np.sort(self._touched[:nt])  # the new links in the order of their fluid cells
        # a build of all links writes them into the other buffer, a partial one into _new_*
        out_x, out_q = (self._other_x, self._other_q) if all_links else (self._new_x, self._new_q)
        while True:  # a call that ran out of room counts what it needs: again with that room
            m, nm = kc.add_links(touched, nt, self.flag_flat, self.pid, self.dims, self.fs, out_x, out_q, 0,
                                 self.miss_y, self.miss_q, kept_miss)
            if m <= out_x.shape[0] and nm <= self.miss_y.shape[0]:
                break
            out_x, out_q = self._grow(out_x, m), self._grow(out_q, m)
            self.miss_y = self._grow(self.miss_y, nm, keep=kept_miss)
            self.miss_q = self._grow(self.miss_q, nm, keep=kept_miss)
        if all_links:
            self._other_x, self._other_q = out_x, out_q
            n = m
        else:
            self._new_x, self._new_q = out_x, out_q
            self._other_x = self._grow(self._other_x, self.n_links + m)
            self._other_q = self._grow(self._other_q, self.n_links + m)
            n = kc.merge_links(self.link_x, self.link_q, self.n_links, out_x, out_q, m, touched, nt,
                               self._other_x, self._other_q)
        self.link_x, self._other_x = self._other_x, self.link_x
        self.link_q, self._other_q = self._other_q, self.link_q
        self.n_links, self.n_miss = n, nm

    def _link_args(self):
        return (self.link_x, self.link_q, self.n_links, self.tcell, self.surf_r, self.pid, self.pv, self.pw)

    def fill(self):
        """Write the moving bounce-back values into the particle slots of copy `parity`, after
        fluid.prepare (its halo exchange writes ghost slots), and compute the links' force and
        torque in the same pass (kernels.coupling.fill_and_force). Books the links' mass. Local."""
        fl = self.fluid
        T = numba.get_num_threads()
        if self.acc_t.shape[0] != T:
            self.acc_t = np.zeros((T, self.np, 2 * kc.NC), dtype=np.int64)  # the thread count changed
        dm, hi, lo, phi_, plo = kc.fill_and_force(fl.F, fl.parity * Q * self.GS, self.GS, self.dims, *self._link_args(),
                                                  self.rho_wall, self.galilean, self.force, self.torque, self.acc_link,
                                                  self.acc_t, self.fs, self.flag_flat, self.rho_ref, self.fs_mass,
                                                  self.fs_phi)
        kc.missing_faces(self.miss_y, self.miss_q, self.n_miss, self.dims, self.lo, self.period, self.px, self.pid,
                         self.acc_link)
        self.book_links += dm
        self.book_links_fixed += (int(hi) << 26) + int(lo)
        self.pending_fixed = (int(phi_) << 26) + int(plo)

    def forces(self):
        """(force, torque), (n, 3) each: the hydrodynamic force and torque (about the centre) on
        each particle row of the last map, from this rank's links as the last fill found them
        (and, with `impulse`, the momentum of the cells the last map covered and uncovered),
        lattice units (momentum per step), with the contact patches at the particle's mean
        link pressure (corrected). Ghost rows hold this rank's part for the owner; a run sums
        forces_fixed over the ranks instead (parlbm.phases.CouplingPhase). Local."""
        return self.corrected(self.fixed_value(self.forces_fixed()), self.rho_ref)

    def forces_fixed(self):
        """The sums of fill_and_force's components (kernels.coupling.fill_and_force) in fixed
        point, the covered and uncovered cells' momentum added (with `impulse`): (n, 2 NC)
        int64, the high parts then the low parts, so that a value is hi 2^(26 - FORCE_EXP) +
        lo 2^-FORCE_EXP (fixed_value). Sums of these over ranks are exact (Migrator.return_sums
        with them as integer-valued floats): the same bits on any decomposition. Local."""
        return self.acc_link + self.acc_imp if self.impulse else self.acc_link.copy()

    @staticmethod
    def fixed_value(acc):
        """The NC sums, (n, NC), of fixed-point sums acc (n, 2 NC) (forces_fixed)."""
        acc = np.asarray(acc)
        nc = kc.NC
        return np.ldexp(acc[:, :nc].astype(np.float64), 26 - kc.FORCE_EXP) + np.ldexp(acc[:, nc:].astype(np.float64),
                                                                                      -kc.FORCE_EXP)

    @staticmethod
    def corrected(v, rho_ref=0.0):
        """(force, torque), (n, 3) each, from the sums v (n, NC) of a particle's links over all
        ranks (fixed_value). The momentum exchange carries the fluid's absolute pressure rho / 3
        on every link; over a closed surface it cancels, but a particle touching a wall or
        another particle has no links on the contact patch and would be pressed onto it by
        rho / 3 times the patch (a sphere settling onto the floor of its tank felt 160 times
        its weight). The patch gets the particle's mean link pressure instead: force - 2
        rho_m sum w_q c_qb, torque - 2 rho_m sum w_q r x c_qb, rho_m = sum (f_in + f_out) / 2 /
        sum w_q. Nothing changes for a particle with its whole surface in the fluid: the force
        sum is exactly zero in fixed point, the torque sum to round-off (the lever arms of
        neighbouring cells are rounded apart). With a free surface the links' force is relative
        to the gas pressure rho_ref / 3, and so is the patches' (rho_m - rho_ref); a particle
        without liquid links gets no patch force."""
        v = np.asarray(v)
        w = v[:, 13]
        rho_m = np.divide(v[:, 12], w, out=np.full_like(w, rho_ref), where=w > 0)[:, None] - rho_ref
        return v[:, 0:3] - 2.0 * rho_m * v[:, 6:9], v[:, 3:6] - 2.0 * rho_m * v[:, 9:12]

    def link_forces(self):
        """The links' force and torque recomputed from copy `parity` (kernels.link_forces), e.g.
        after the fluid changed the slots' sources. Local."""
        fl = self.fluid
        f, t = np.zeros_like(self.force), np.zeros_like(self.torque)
        kc.link_forces(fl.F, fl.parity * Q * self.GS, self.GS, self.dims, *self._link_args(), self.galilean, f, t)
        return f, t

    # -- lubrication ---------------------------------------------------------------------
    def lubrication(self, mu, walls=None, h_c=LUB_H_C, h_min=LUB_H_MIN, mass=None, cap=LUB_CAP):
        """Normal lubrication corrections (kernels.coupling.lubrication_pairs / _walls) for the
        particles of the last map, (force, torque) (n, 3): between component spheres of
        different particles and, with `walls` = (normals (k, 3) into the fluid, offsets (k,)),
        between components and the planes n . x = d. `mu` the lattice dynamic viscosity
        (rho nu); thresholds in cells. Pairs are counted once per rank that holds both
        particles: the caller keeps the owner's share. `mass` (n,): the particles' masses
        (lattice units) for the cap (kernels.coupling.lubrication_pairs); None: no cap. Local."""
        centres, rad, parent = self.comp
        pm = np.ones(self.np) if mass is None else np.ascontiguousarray(mass, dtype=np.float64)
        cap = 0.0 if mass is None else float(cap)
        vel = self.pv[parent] + np.cross(self.pw[parent], self._nearest(centres - self.px[parent]))
        force = np.zeros((self.np, 3))
        torque = np.zeros((self.np, 3))
        kc.lubrication_pairs(centres, rad, parent, np.ascontiguousarray(vel), self.px, self.period, float(mu),
                             float(h_c), float(h_min), force, torque, pm, cap)
        if walls is not None:
            wn = np.ascontiguousarray(walls[0], dtype=np.float64).reshape(-1, 3)
            wd = np.ascontiguousarray(walls[1], dtype=np.float64).reshape(-1)
            kc.lubrication_walls(centres, rad, parent, np.ascontiguousarray(vel), self.px, self.period, wn, wd,
                                 float(mu), float(h_c), float(h_min), force, torque, pm, cap)
        return force, torque

    def _nearest(self, d):
        L = self.period
        per = L > 0
        out = d.copy()
        out[:, per] -= L[per] * np.rint(d[:, per] / L[per])
        return out

    # -- diagnostics ----------------------------------------------------------------------
    def book(self) -> float:
        """The fluid mass the coupling added since the start (this rank): uncovered cells plus
        moving links minus covered cells. Fluid mass now = fluid mass before the first map +
        this, to round-off. Local."""
        return self.book_uncovered + self.book_links - self.book_covered

    def covered_cells_global(self):
        """Global flat indices (I + Nx (J + Ny K)) and masses of the interior cells the last map
        covered, in the kernel's order: per-cell values for an exact sum over ranks."""
        return self._global(self._cov[:self.n_cov]), self.cov_mass[:self.n_cov].copy()

    def uncovered_cells_global(self):
        """As covered_cells_global, for the cells the last map uncovered (the refill masses)."""
        return self._global(self._unc[:self.n_unc]), self.unc_mass[:self.n_unc].copy()

    def _global(self, x):
        nx, ny, _ = (int(v) for v in self.dims)
        k, r = np.divmod(x, nx * ny)
        j, i = np.divmod(r, nx)
        lo = self.lo.astype(np.int64)
        I, J, K = ((a + o) % n for a, o, n in zip((i, j, k), lo, self.global_shape))
        inside = (i >= 1) & (i <= nx - 2) & (j >= 1) & (j <= ny - 2) & (k >= 1) & (k <= self.dims[2] - 2)
        return np.where(inside, I + self.global_shape[0] * (J + self.global_shape[1] * K), -1)

    def fluid_mass(self) -> float:
        """Mass of the interior FLUID cells in copy `parity` (this rank; math.fsum). Local."""
        fl = self.fluid
        f = fl.copy(fl.parity)[:, 1:-1, 1:-1, 1:-1]
        m = fl.flag[1:-1, 1:-1, 1:-1] == FLUID
        return math.fsum(f[:, m].ravel())

    def particle_cells(self) -> int:
        """Interior particle cells of this block."""
        return int(np.count_nonzero(self.fluid.flag[1:-1, 1:-1, 1:-1] == PARTICLE))
