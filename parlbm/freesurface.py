"""Free surface by mass tracking on one rank's block, distributed through ghost layers.

A step: stream-collide the fluid runs (the fast generated kernel) and the interface cells
(reconstruction from gas, mass exchange), then convert filled / emptied interface cells,
keeping the interface layer closed and the total mass exact (see kernels/freesurface.py).
Flags, mass, fill and the excess-mass shares travel in the ghost layers between the
conversion passes, so every rank takes the same decisions as a single rank would: results
are bit-identical on any decomposition. Everything here is collective.
"""
from __future__ import annotations

import numpy as np

from mpi4py import MPI

from decomposition.halo import (OFFSETS, HaloExchange, SelectedHalo, _INDEX, _copy_selected, _flat_cells,
                                _region, finish_counts, selected_components)
from parlbm import boundaries
from parlbm.flags import FLUID, GAS, INTERFACE, REVERTED, TO_FLUID, TO_GAS
from parlbm.kernels import freesurface as kf
from parlbm.kernels.codegen import cell_strides
from parlbm.lattice import C, Q

RHO_GAS = 1.0  # gas pressure in lattice density (surface tension neglected)
EPS = 1e-3  # conversion thresholds m > (1 + EPS) rho and m < -EPS rho (Thuerey 2007)
LONELY = 0.1  # stray interface cells: fill above 1 - LONELY without gas, empty below LONELY without fluid


def _table(*flags):
    """uint8[256]: 1 for the given flag values."""
    t = np.zeros(256, np.uint8)
    t[list(flags)] = 1
    return t


class FreeSurface:
    """Free-surface state and step for a Fluid (parlbm.fluid.Fluid) whose flags hold GAS,
    FLUID and INTERFACE cells."""

    def __init__(self, fluid):
        self.fl = fl = fluid
        sub, shape = fl.sub, fl.shape
        self.shape_arr = np.array(shape, dtype=np.int64)
        self.strides = cell_strides(shape)
        self.mass = np.zeros(shape, order="F")
        self.phi = np.zeros(shape, order="F")
        self.share = np.zeros(shape, order="F")
        self.flag_tmp = np.zeros(shape, dtype=np.uint8, order="F")
        self.flat = {n: a.ravel(order="K") for n, a in
                     (("flag", fl.flag), ("mass", self.mass), ("phi", self.phi), ("share", self.share),
                      ("tmp", self.flag_tmp))}
        flat_flag = self.flat["flag"]
        self.flag64 = flat_flag[: flat_flag.size // 8 * 8].view(np.uint64)  # word-wise scans
        self.h_flag = HaloExchange(sub, fl.flag, tag_offset=100)
        self.h_mass = HaloExchange(sub, self.mass, tag_offset=200)
        self.h_phi = HaloExchange(sub, self.phi, tag_offset=300)
        # the shares are read at the ghosts that convert (gather_and_finalise): only those
        # travel (a cell that reverts after the flags' exchange sends its share of 0)
        self.h_share = SelectedHalo(sub, self.flat["share"], 1, self.flat["flag"], _table(TO_FLUID, TO_GAS, REVERTED),
                                    ncomp=1, tag_offset=400)
        # after the conversions the mass and fill of the interface ghosts (the others follow
        # from their flags, which travel first)
        self.x_fill = InterfaceFill(sub, self.flat["flag"], self.flat["mass"], self.flat["phi"])
        self.h_full = [HaloExchange(sub, fl.copy(p), tag_offset=500) for p in (0, 1)]  # after a restart
        # With a rheology an interface cell takes the mean tau of its fluid neighbours, ghosts
        # included: their tau of this step comes from the neighbour (or the periodic image).
        self.h_tau = (HaloExchange(sub, fl.tau_field.reshape(shape, order="F"), tag_offset=700)
                      if fl.rheology is not None else None)
        G = fl.G
        # Moments of the cells of the outer interior layer that a neighbour's new interface
        # cells read as ghosts (init_new_interface): mom[c * GS + x], at F's copy stride GS
        # (the kernels index both with it); sent after the closures, for the few cells next
        # to a neighbour's new interface cells (SourceMoments)
        self.mom = np.empty(4 * fl.GS)  # read only where written (the exchange)
        self.x_mom = SourceMoments(sub, self.mom, fl.GS, self.flat["flag"])
        # the population halo of the step leaves out the gas cells (their slots are written
        # by the interface cells' reconstruction before any cell pulls from them); it finishes
        # after the flags of the conversions (phases.TimeStep joins the two)
        fl.select_halo(self.flat["flag"], 1 - _table(GAS))
        nx, ny, nz = shape
        # outputs of the kernels, read only up to the counts they return: not zeroed (a
        # re-split builds these again, and zeroing them cost more than the rest of the build)
        self.run_start = np.empty(nz * ny * (nx // 2 + 1), dtype=np.int64)  # see kf.runs_and_interface
        self.run_len = np.empty_like(self.run_start)
        self.icells_buf = np.empty(G, dtype=np.int64)
        self.lone_buf = np.empty(G, dtype=np.int64)  # interface cells interface_exchange_collide takes
        self.joined_buf = np.empty(G, dtype=np.int64)  # those in the fluid runs (interface_exchange)
        self.ghosts_buf = np.empty(G, dtype=np.int64)  # ghost interface cells
        # z planes with liquid at the last rebuild: the lists skip the dry planes whose
        # neighbours are dry too (kf.runs_and_interface); not with particles, whose cells
        # turn liquid where they leave (the coupling sets skip_dry False)
        self.skip_dry = True
        self.live = np.ones(nz, dtype=np.uint8)
        self.todo = np.empty(nz, dtype=np.int64)
        self.conv_buf = np.empty(G, dtype=np.int64)  # interface cells marked to convert
        self.band_buf = np.empty(G, dtype=np.int64)
        self.band_mark = np.zeros(G, dtype=np.uint8)
        self.mark_new = np.zeros(G, dtype=np.uint8)  # scratch of kf.mark
        self.iclipped = np.zeros(0, dtype=np.int64)
        self.tau_flat = fl.tau_field if fl.rheology is not None else np.zeros(1)
        self.wall_dm = np.zeros(fl.G)  # mass through each interface cell's wall links (Links.fill)
        self.rho_in = np.zeros(fl.G)  # density each interface cell streams in (interface_exchange, for mark)
        self.nconv = 0  # interface cells marked to convert in this step (mark -> the band)
        self.band = self.band_buf[:0]  # cells around the conversions of this step
        # views: the arrays stay the free surface's (phases.memory_by_phase counts them here)
        fl.links.attach_free_surface(self.wall_dm.view(), self.flat["phi"], RHO_GAS, fl.g)

    # -- set-up ------------------------------------------------------------------------------
    def initialise(self, fill, rho, u=(0.0, 0.0, 0.0)):
        """Flags and mass from a ghosted liquid fraction `fill` (0..1), equilibrium populations
        at rho (ghosted array) and u. Cells with fill 1 are fluid, 0 gas, others interface with
        m = fill rho; fluid cells touching gas become interface (closed layer). Collective."""
        fl = self.fl
        solid = (fl.flag == boundaries.SOLID) | (fl.flag == boundaries.PARTICLE)
        flag = np.where(fill >= 1.0 - 1e-12, FLUID, np.where(fill <= 1e-12, GAS, INTERFACE))
        flag = np.where(solid, fl.flag, flag).astype(np.uint8)
        gas = flag == GAS
        near_gas = np.zeros_like(gas)
        from parlbm.lattice import C

        for c in C[1:]:
            near_gas |= np.roll(gas, shift=tuple(-c), axis=(0, 1, 2))
        near_gas[0, :, :] = near_gas[-1, :, :] = False  # rolled across the ghost layer: ignore
        near_gas[:, 0, :] = near_gas[:, -1, :] = False
        near_gas[:, :, 0] = near_gas[:, :, -1] = False
        flag = np.where((flag == FLUID) & near_gas, INTERFACE, flag).astype(np.uint8)
        fl.flag[...] = flag
        rho = np.asarray(rho, dtype=np.float64) * np.ones(fl.shape)
        self.mass[...] = np.where(flag == INTERFACE, np.minimum(fill, 1.0) * rho,
                                  np.where(flag == FLUID, rho, 0.0))
        self.phi[...] = np.where(flag == FLUID, 1.0, np.where(flag == INTERFACE, self.mass / rho, 0.0))
        fl.initialise(rho, u)  # equilibrium on fluid + interface cells, prepare()
        for h in (self.h_flag, self.h_mass, self.h_phi):  # three messages in flight at once
            h.start()
        for h in (self.h_flag, self.h_mass, self.h_phi):
            h.finish()
        self.rebuild()
        fl.prepare()

    def rebuild(self):
        """Fluid runs and interface list from the flags (interior). Local."""
        fl = self.fl
        # Without a rheology, interface cells with a fluid neighbour join the fluid runs (their
        # gas links are reconstructed into the gas slots first); the generated kernels then
        # do the same TRT + Guo collision that interface_exchange_collide does.
        merge = fl.rheology is None
        links = fl.links
        nr, ni, nl, nj, ng, nf, nw = kf.runs_and_interface(
            self.shape_arr, self.flat["flag"], self.flag64, merge, self.run_start, self.run_len, self.icells_buf,
            self.lone_buf, self.joined_buf, self.ghosts_buf, links.cell_x, links.plane_start, links.wet_buf,
            links.cell_other, links.row_lo, links.row_hi, self.skip_dry, self.live, self.todo)
        links.set_cells(links.wet_buf[:nw])
        fl.set_runs(self.run_start[:nr], self.run_len[:nr], nf)
        self.icells = self.icells_buf[:ni]
        self.lone = self.lone_buf[:nl]
        self.joined = self.joined_buf[:nj]
        self.ghosts = self.ghosts_buf[:ng]

    # -- time step: the pieces parlbm.phases.FreeSurfacePhase puts around the fluid's -----------
    def exchange_interface(self):
        """Before the fluid's stream-collide (which pulls the gas slots it writes): mass exchange
        and gas reconstruction of the interface cells in the fluid runs. Local."""
        fl, f = self.fl, self.flat
        kf.interface_exchange(fl.F, fl.parity * Q * fl.GS, fl.GS, *self.strides, self.joined, f["flag"], f["mass"],
                              f["phi"], self.wall_dm, RHO_GAS, *fl.g, self.rho_in)

    def collide_interface(self):
        """After the fluid's stream-collide (with a rheology the interface cells take the fluid's
        tau of this step): exchange, stream and collide the other interface cells. Local."""
        fl, f = self.fl, self.flat
        G, p = fl.GS, fl.parity
        rh = fl.rheology
        if self.iclipped.shape[0] < len(self.lone):
            self.iclipped = np.zeros(2 * len(self.lone), dtype=np.int64)
        clipped = self.iclipped[: len(self.lone)]
        clipped[:] = 0
        kf.interface_exchange_collide(fl.F, p * Q * G, G, *self.strides, self.lone, f["flag"], f["mass"], f["phi"],
                                      self.wall_dm, RHO_GAS, *fl.g, self.rho_in, (1 - p) * Q * G, fl.omp, fl.omm,
                                      self.tau_flat, fl.rparams, -1 if rh is None else rh.model_id,
                                      rh is not None and rh.collision == "trt", clipped)

    def mark(self):
        """After the parity swap: the interface cells that fill or empty. Local; then the
        flags travel."""
        f = self.flat
        self.nconv = kf.mark(self.rho_in, self.shape_arr, self.icells, f["flag"], f["mass"], f["phi"], EPS, LONELY,
                             self.mark_new, self.conv_buf)

    def close_after_filling(self):
        """The band of cells around the conversions; gas neighbours of filled cells become
        interface. Local; then the flags travel."""
        f = self.flat
        nb = kf.build_band(self.shape_arr, self.conv_buf[:self.nconv], self.ghosts, f["flag"], self.band_mark,
                           self.band_buf)
        self.band = self.band_buf[:nb]
        kf.close_layer(self.shape_arr, self.band, f["flag"], f["tmp"], True)

    def close_after_emptying(self):
        """Fluid neighbours of emptied cells become interface; the moments of the cells next
        to a neighbour's new interface cells. Local; then the flags and those moments
        travel."""
        kf.close_layer(self.shape_arr, self.band, self.flat["flag"], self.flat["tmp"], False)
        fl = self.fl
        self.x_mom.pack(fl.F, fl.parity * Q * fl.GS)

    def excess_shares(self):
        """Populations of new interface cells, and the excess mass shares of converted cells.
        Local; then the shares travel."""
        fl, f = self.fl, self.flat
        base = fl.parity * Q * fl.GS
        kf.init_new_interface(fl.F, base, fl.GS, self.shape_arr, self.band, f["flag"], self.mom)
        kf.excess_shares(fl.F, base, fl.GS, self.shape_arr, self.band, f["flag"], f["mass"], f["share"])

    def gather_shares(self):
        """Receivers gather the shares; the conversions are final. Local; then flags, mass and
        fill travel."""
        fl, f = self.fl, self.flat
        kf.gather_and_finalise(fl.F, fl.parity * Q * fl.GS, fl.GS, self.shape_arr, self.band, f["flag"], f["mass"],
                               f["share"], f["tmp"], f["phi"])

    # -- diagnostics -----------------------------------------------------------------------------
    def clipped_cells(self) -> int:
        """Interface cells whose relaxation time was clipped in the last step. Local."""
        return int(self.iclipped[: len(self.lone)].sum())

    def fill(self):
        """Liquid fraction of the interior cells: fluid 1, interface m/rho, gas and solid 0."""
        return self.phi[1:-1, 1:-1, 1:-1].copy()


class _FaceMessages:
    """Messages of variable length to the neighbours at the 26 offsets, one per side's layer
    of cells, `width` values per cell at most: the skeleton of SourceMoments and
    InterfaceFill. `_send`: (dest, tag, side d, the side's outer layer cells, buffer);
    `_recv`: (source, tag, the ghost cells of side -d in the sender's order, buffer);
    `_local`: (d, cells, their ghost images) for a neighbour that is this block."""

    CHECKPOINT_COVERAGE = {"_requests": "scratch of one exchange"}

    def _sides(self, sub, width, tag0, sides):
        grid, gshape, shape, me = sub.grid, sub.ghosted_shape, sub.shape, sub.grid.rank
        self.comm = grid.comm
        self._send, self._recv, self._local = [], [], []
        for d in sides:
            dest, source = grid.neighbour(d), grid.neighbour(tuple(-s for s in d))
            if dest == MPI.PROC_NULL and source == MPI.PROC_NULL:
                continue
            md = tuple(-s for s in d)
            cells = _flat_cells(gshape, _region(shape, d, False))
            ghosts = _flat_cells(gshape, _region(shape, md, True))
            if dest == me:
                self._local.append((d, cells, ghosts))
                continue
            tag = tag0 + _INDEX[md]
            if dest != MPI.PROC_NULL:
                self._send.append((dest, tag, d, cells, np.empty(width * len(cells))))
            if source != MPI.PROC_NULL:
                self._recv.append((source, tag, ghosts, np.empty(width * len(cells))))
        self._requests = None

    def _post(self, counts):
        """Post the receives and send the first counts[i] values of each send buffer."""
        if self._requests is not None:
            raise RuntimeError(f"{type(self).__name__}.start() called twice without finish()")
        reqs = [self.comm.Irecv(buf, source=src, tag=tag) for src, tag, _, buf in self._recv]
        reqs += [self.comm.Isend(buf[:n], dest=dst, tag=tag) for (dst, tag, _, _, buf), n in zip(self._send, counts)]
        self._requests = reqs

    def _received(self):
        """Wait; [(source, tag, ghosts, buffer, values received)] of the receives."""
        if self._requests is None:
            raise RuntimeError(f"{type(self).__name__}.finish() called without start()")
        reqs, self._requests = self._requests, None
        if not reqs:
            return []
        counts = finish_counts(reqs, [r[-1] for r in self._recv])
        return [(*r, n) for r, n in zip(self._recv, counts)]


class SourceMoments(_FaceMessages):
    """Ghost exchange of the moments (rho, j) that init_new_interface reads from ghost cells:
    a new interface cell beside a rank's face takes the mean of its liquid neighbours,
    ghosts included. Only the cells of each side's outer interior layer that are sources
    with a new interface cell (NEW_IF) across that side are sent (kernels.freesurface.
    pack_source_moments), with their place in the side's layer; the receiver writes those
    ghosts only (the other ghosts' entries are never read). Sent after the closures, whose
    flags (NEW_IF among them) have come in: a few cells a step, or none, instead of a face
    of moments. `pack(F, base)` computes them (work of the step; periodic images within the
    block are written then), start() / finish() exchange them. Collective."""

    CHECKPOINT_COVERAGE = {"_requests": "scratch of one exchange", "_counts": "scratch of one exchange"}

    def __init__(self, sub, mom, stride, flag):
        self.mom, self.stride, self.flag = mom, int(stride), flag
        strides = np.array(cell_strides(sub.ghosted_shape), dtype=np.int64)
        # the sides some populations cross, and the offsets of the neighbours across each
        self._offs = {d: (np.asarray(C)[qs] @ strides).astype(np.int64)
                      for d in OFFSETS for qs in [selected_components(C, d)] if len(qs)}
        self._sides(sub, 5, 600, list(self._offs))
        self._counts = [0] * len(self._send)

    @property
    def active(self):
        return bool(self._send or self._recv or self._local)

    def pack(self, F, base):
        """The moments to send (copy `base` of F), and those of the periodic images within
        the block. Local."""
        G = self.stride
        for i, (_, _, d, cells, buf) in enumerate(self._send):
            self._counts[i] = kf.pack_source_moments(F, base, G, cells, self._offs[d], self.flag, buf)
        for d, cells, images in self._local:
            kf.copy_source_moments(F, base, G, cells, self._offs[d], self.flag, images, self.mom)

    def start(self):
        self._post(self._counts)

    def finish(self):
        for src, tag, ghosts, buf, n in self._received():
            if not kf.unpack_source_moments(buf, n, ghosts, self.stride, self.mom):
                raise RuntimeError(f"SourceMoments: a cell index out of range came from rank {src} (tag {tag})")


class InterfaceFill(_FaceMessages):
    """Ghost exchange of the mass and fill after the conversions: of each side's layer only
    the interface cells' (kernels.freesurface.pack_interface_fill); the receiver sets the
    other ghosts' fill from their flags (fluid 1, others 0), which must have come in first
    (the flags' exchange is finished before this one). The message's size is checked against
    the receiver's interface ghosts. Periodic images within the block are copied whole in
    start(). Collective."""

    CHECKPOINT_COVERAGE = {"_requests": "scratch of one exchange", "_counts": "scratch of one exchange",
                           "_all": "a constant (every flag passes)", "_comp": "a constant (one component)"}

    def __init__(self, sub, flag, mass, phi):
        self.flag, self.mass, self.phi = flag, mass, phi
        self._sides(sub, 2, 1300, OFFSETS)
        self._counts = [0] * len(self._send)
        self._all = np.ones(256, np.uint8)  # the periodic images: every cell
        self._comp = np.zeros(1, np.int64)

    def start(self):
        for i, (_, _, _, cells, buf) in enumerate(self._send):
            self._counts[i] = kf.pack_interface_fill(cells, self.flag, self.mass, self.phi, buf)
        self._post(self._counts)
        for _, cells, images in self._local:
            for a in (self.mass, self.phi):
                _copy_selected(a, 0, 1, self._comp, cells, images, self.flag, self._all)

    def finish(self):
        for src, tag, ghosts, buf, got in self._received():
            n = kf.unpack_interface_fill(ghosts, self.flag, self.mass, self.phi, buf)
            if n != got:
                raise RuntimeError(f"InterfaceFill: {got} values came from rank {src} (tag {tag}), {n} "
                                   f"expected for the {n // 2} interface ghosts here: the flags differ")
