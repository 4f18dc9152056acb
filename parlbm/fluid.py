"""The lattice-Boltzmann fluid on one rank's block: populations, halo, boundaries, step.

State between steps is always "prepared": copy `parity` of F holds post-collision
populations of the fluid cells, its ghost cells are exchanged and its solid slots are
filled, so moments, forces and snapshots can be read at any time without extra work.
"""
from __future__ import annotations

import math

import numpy as np

from decomposition.halo import HaloExchange
from parlbm import boundaries
from parlbm.kernels import boundary as kb
from parlbm.kernels import codegen
from parlbm.kernels.codegen import stream_collide_kernels, wants_prefetch
from parlbm.lattice import C, Q

TRT_MAGIC = 3.0 / 16.0


def relaxation_rates(tau: float, collision: str, magic: float = TRT_MAGIC) -> tuple[float, float]:
    """(omega_plus, omega_minus). BGK: both 1/tau. TRT: Lambda = (tau+ - 1/2)(tau- - 1/2)."""
    omp = 1.0 / tau
    if collision == "bgk":
        return omp, omp
    tau_m = 0.5 + magic / (tau - 0.5)
    return omp, 1.0 / tau_m


VECTOR_BYTES = 32
"""The generated kernels' vector width in bytes of one population (AVX2 on the 2-core VM:
runs of a multiple of 4 fp64 cells take the vector loop only; Fluid._use_runs)."""

NO_WRAP = np.zeros(4, dtype=np.int64)
"""The kernels' `wrap` argument that writes no periodic images (codegen.wrap_lines: the axes
with images, then the block's ghosted z planes)."""


class ConstantTau:
    """One relaxation time for the whole fluid (no rheology / LES phase): the plain generated
    stream-collide kernels (kernels.codegen) and no per-cell array."""

    def __init__(self, lay, tau, omp, omm, prefetch):
        self.tau, self.omp, self.omm = tau, omp, omm
        self.kernels = stream_collide_kernels(lay, prefetch)
        self.tau_field = np.full(1, tau)  # a placeholder the free-surface kernels accept
        self.params = np.zeros(1)
        self.clipped = np.zeros(1, dtype=np.int64)

    # the kernel reads the source copy only and writes the other: a cell may be updated twice
    # (kernels.boundary.vector_runs)
    pure = True

    def collide(self, parity, F, run_start, run_len, run_chunk, g, wrap=NO_WRAP):
        self.kernels[parity](F, run_start, run_len, run_chunk, wrap, self.omp, self.omm, *g)

    def clipped_cells(self) -> int:
        return 0

    def tau_interior(self, shape):
        return np.full(tuple(int(s) for s in shape), self.tau)


class Fluid:
    """Populations of one subdomain. `sub`: decomposition.cartesian.Subdomain."""

    # names of the pieces of a step in `laps` (the free surface books its own between them)
    LAP_COLLIDE = "fluid: stream-collide"
    LAP_PREPARE = "fluid: halo exchange, wall links"

    def __init__(self, sub, flag, bid, table, tau, collision="trt", gravity=(0.0, 0.0, 0.0),
                 dtype=np.float64, magic=TRT_MAGIC, rheology=None, buffer=None, links=None):
        """`rheology`: a parlbm.rheology.Rheology (the local relaxation time of the rheology /
        LES phase, parlbm.rheology.LocalTau) or None (one tau, ConstantTau). `buffer`: the
        buffer of the last block's populations (a re-split's: its pages are mapped already, and
        shift_planes has put this block's current copy at its offset, z_offset), taken when it
        has this block's size and dtype, else they get a new one. `links`: the wall links of
        the last block and its plane shift, whose links of planes both blocks have are taken
        (boundaries.Links' `reuse`)."""
        self.sub = sub
        self.shape = tuple(sub.ghosted_shape)
        self.G = int(np.prod(self.shape))  # cells of the ghosted block
        # the copy stride of F (codegen.layout): the cells of a block with the grid's capacity
        # of z planes (Subdomain.copy_cells), the same for any z cuts, so that the kernels
        # are the same too (parlbm.balancer)
        self.layout = codegen.layout(self.shape, sub.copy_cells)
        self.GS = self.layout[2]
        self.dtype = np.dtype(dtype)
        self.flag = flag
        self.bid = bid
        self.table = table
        self.omp, self.omm = relaxation_rates(tau, collision, magic)
        self.tau = tau
        self.g = tuple(float(v) for v in gravity)
        size = 2 * Q * self.GS
        # With a z capacity the populations sit in a longer buffer at an offset of as many
        # planes as the block's first interior plane is from the domain's (z_offset): a z
        # re-split then leaves the planes a rank keeps where they are, in both copies, and
        # moves only the planes that change hands (decomposition.redistribute.shift_planes);
        # the buffer is longer than the two copies by a plane of cells per z plane of the
        # domain (a few per cent of the populations).
        self.offset = self.z_offset(sub)
        with_capacity = sub.grid.z_capacity is not None
        total = size + (self.shape[0] * self.shape[1] * int(sub.grid.global_shape[2]) if with_capacity else 0)
        if (buffer is not None and buffer.dtype == self.dtype and buffer.ndim == 1 and buffer.size == total
                and self.offset + size <= total):
            self.buffer = buffer
        else:
            self.buffer = np.zeros(total, dtype=self.dtype)
            if with_capacity:
                # touched now, not when a re-split first moves planes into the capacity
                # (page faults: 72 of the first re-split's 138 ms on the dam break of
                # `parlbm bench --only balance_on`); the memory is the run's in any case
                self.buffer.fill(0.0)
        self.F = self.buffer[self.offset:self.offset + size]  # what every kernel takes
        # lattice mass that came in through open faces (this rank), an exact integer in units
        # of 2^-kernels.boundary.INFLOW_EXP (Links.inflow): rank-invariant sums
        self.boundary_inflow = 0
        self.pending_inflow = 0
        self.parity = 0
        self.rheology = rheology  # parlbm.rheology.Rheology or None (constant tau)
        # the allocated bytes (with a z capacity, more than the block touches): the same choice,
        # hence the same kernels, for any z cuts
        prefetch = wants_prefetch(self.F.nbytes * sub.grid.size)
        if rheology is None:
            self.relax = ConstantTau(self.layout, tau, self.omp, self.omm, prefetch)
        else:
            from parlbm.rheology import LocalTau

            self.relax = LocalTau(self.shape, self.layout, rheology, prefetch)
        self.kernels = self.relax.kernels
        self.halos = [HaloExchange(sub, self.copy(p), stencil=C) for p in (0, 1)]
        self.selected = None  # a SelectedHalo for the messages of the step's halo (select_halo)
        self.wrap = NO_WRAP  # the axes whose periodic images the kernels write (kernel_wrap)
        self.rebuild(links)
        self.forces = np.zeros((len(table.kind), 3))

    # the rheology phase's arrays, by the names the tests and the free surface use
    tau_field = property(lambda self: self.relax.tau_field)
    clipped = property(lambda self: self.relax.clipped)
    rparams = property(lambda self: self.relax.params)

    def rebuild(self, reuse=None):
        """Recompute fluid runs and boundary links from the flag field (`reuse`: see
        boundaries.Links). Local."""
        self.rebuild_runs()
        self.links = boundaries.Links(self.flag, self.bid, self.table, reuse)

    def rebuild_runs(self):
        """Recompute the fluid runs from the flag field, keeping the links: after particle
        cells (flags.PARTICLE) were set or cleared (the coupling's map), which leave the wall
        links as they are (boundaries.Links). The arrays of rebuild(), in a fraction of its
        time (kernels.boundary.flag_runs). Local."""
        nx, ny, nz = self.shape
        cap = max(1, (nz - 2) * (ny - 2) * (nx // 2))
        if getattr(self, "_run_buf", None) is None or self._run_buf[0].size < cap:
            self._run_buf = (np.zeros(cap, np.int64), np.zeros(cap, np.int64))
        n, cells = kb.flag_runs(self.flag, boundaries.FLUID, *self._run_buf)
        self._use_runs(self._run_buf[0][:n], self._run_buf[1][:n], int(cells), copy=True)

    def set_runs(self, run_start, run_len, fluid_cells):
        """Take the runs of cells the stream-collide kernels update (flat start index and
        length) from a phase that changes the flags every step (the free surface). Local."""
        self._use_runs(run_start, run_len, fluid_cells)

    def _use_runs(self, run_start, run_len, fluid_cells, copy=False):
        """The runs the kernels take (run_start, run_len, run_chunk) from the runs of fluid
        cells: with a kernel that may update a cell twice (ConstantTau.pure), a run whose
        length is not a multiple of VECTOR_BYTES of populations ends with an overlapping
        piece of that many cells (kernels.boundary.vector_runs): the generated kernels'
        scalar remainder loop costs about twice a vector cell (2-core VM, 64^3: runs of 4k
        cells 27 ns a cell on one thread, of 4k + 2 or 4k + 3 cells ~45 ns). `copy`: the
        caller reuses its arrays (else they are kept as they are). Local."""
        n = len(run_len)
        if self.relax.pure:
            buf = getattr(self, "_vec_buf", None)
            if buf is None or buf[0].size < 2 * n:
                buf = self._vec_buf = (np.zeros(max(2 * n, 16), np.int64), np.zeros(max(2 * n, 16), np.int64))
            width = max(1, VECTOR_BYTES // self.dtype.itemsize)
            m = kb.vector_runs(run_start, run_len, n, width, *buf)
            self.run_start, self.run_len = buf[0][:m], buf[1][:m]
        elif copy:
            self.run_start, self.run_len = run_start.copy(), run_len.copy()
        else:
            self.run_start, self.run_len = run_start, run_len
        self.run_chunk = boundaries.run_chunks(self.run_len)
        self.fluid_cells = int(fluid_cells)

    @staticmethod
    def z_offset(sub):
        """The offset of a block's populations in their buffer (elements): its first interior
        z plane's global index times the cells of a plane, with a z capacity; else 0."""
        nx, ny, _ = sub.ghosted_shape
        return int(sub.start[2]) * nx * ny if sub.grid.z_capacity is not None else 0

    def copy(self, p):
        """View of population copy p as [q, i, j, k] (ghosted; cells stored x fastest)."""
        nx, ny, nz = self.shape
        flat = self.F[p * Q * self.GS : (p + 1) * Q * self.GS].reshape((Q, self.GS))[:, :self.G]
        return flat.reshape((Q, nz, ny, nx)).transpose(0, 3, 2, 1)

    def initialise(self, rho=1.0, u=(0.0, 0.0, 0.0)):
        """Equilibrium at rho (scalar or ghosted array) and u (3-vector or ghosted (..., 3)). Collective."""
        rho_a = np.asfortranarray(np.broadcast_to(np.asarray(rho, dtype=np.float64), self.shape))
        u_a = np.ascontiguousarray(np.broadcast_to(np.asarray(u, dtype=np.float64), self.shape + (3,)))
        self.parity = 0
        kb.set_equilibrium(self.F, 0, np.array(self.shape), self.flag, boundaries.FLUID, rho_a, u_a)
        self.prepare()

    def prepare(self):
        """Exchange ghosts of the current copy and fill its solid slots. Collective."""
        self.halos[self.parity].exchange()
        self.fill_walls()

    def kernel_wrap(self):
        """Let the stream-collide kernels write the periodic images on the axes where this
        block is alone (codegen.wrap_lines), instead of the step's halo exchange copying them
        within the block. Only for a run whose step writes the populations in the kernels
        alone between stream-collide and halo exchange, or also in the coupling's refill,
        which writes its cells' images (kernels.coupling.wrap_images); not with a free
        surface. Cells outside the runs get no images. prepare() still copies them all.
        Local."""
        grid = self.sub.grid
        self.wrap = np.array([int(grid.periodic[a] and grid.dims[a] == 1) for a in range(3)] + [self.shape[2]],
                             dtype=np.int64)

    def select_halo(self, flag_flat, table):
        """From now on the step's halo (start / finish) sends to the other ranks only the
        cells whose flag passes `table` (decomposition.halo.SelectedHalo; the ghosts of the
        others keep what they held), e.g. not the gas cells of a free surface, whose slots
        are written by the interface cells before any cell pulls from them. The flags of the
        ghost layer must have travelled when the halo finishes. prepare() still sends all.
        No-op without other ranks. Local."""
        from decomposition.halo import SelectedHalo

        sel = SelectedHalo(self.sub, self.F, self.GS, flag_flat, table, stencil=C, tag_offset=800, local=False)
        self.selected = sel if sel.active else None

    def start(self):
        """Start the population halo exchange of the current copy (finish(): wait for it);
        the images within the block only when the kernels do not write them (kernel_wrap)."""
        if self.selected is None:
            self.halos[self.parity].start(local=not self.wrap.any())
            return
        self.selected.start(self.parity * Q * self.GS)
        if not self.wrap.any():
            self.halos[self.parity].copy_local()

    def finish(self):
        if self.selected is None:
            self.halos[self.parity].finish()
        else:
            self.selected.finish()

    def fill_walls(self):
        """Fill the solid slots of the current copy (after its halo exchange, which would
        overwrite ghost slots). Sets `pending_inflow`: the mass the next streaming brings in
        through open faces. Local."""
        p = self.parity
        self.links.fill(self.F, p * Q * self.GS, self.GS, self.flag)
        self.pending_inflow = self.links.inflow(self.F, p * Q * self.GS, self.GS, self.flag)

    def collide_runs(self):
        """Stream-collide the fluid runs from the current copy into the other. Local.
        Books the mass streamed in through open faces into `boundary_inflow` (this rank,
        fixed point)."""
        self.boundary_inflow += self.pending_inflow
        self.relax.collide(self.parity, self.F, self.run_start, self.run_len, self.run_chunk, self.g, self.wrap)

    def swap(self):
        """The copy just written becomes the current one. Local."""
        self.parity ^= 1

    def boundary_inflow_global(self, comm) -> float:
        """Lattice mass that came in through open faces on all ranks since the start: an exact
        integer sum, the same bits on any decomposition. Collective."""
        return math.ldexp(float(comm.allreduce(self.boundary_inflow)), -kb.INFLOW_EXP)

    def step(self):
        """One stream-collide step for this block, outside a run (tests, benchmarks); a run
        composes the same pieces (parlbm.phases.FluidPhase). Collective (halo exchange)."""
        self.collide_runs()
        self.swap()
        self.prepare()

    def clipped_cells(self) -> int:
        """Cells whose relaxation time was clipped in the last step (this rank). Local."""
        return self.relax.clipped_cells()

    def tau_interior(self):
        """Relaxation time of the interior cells (constant tau without rheology). Local."""
        return self.relax.tau_interior(self.sub.shape)

    def obstacle_forces(self):
        """Momentum-exchange force on each boundary id (lattice units), this rank's part. Local."""
        self.links.forces(self.F, self.parity * Q * self.GS, self.GS, self.flag, self.forces)
        return self.forces

    def obstacle_forces_global(self, comm):
        """Momentum-exchange force on each obstacle (lattice units), (n obstacles, 3), over all
        ranks: the same bits on any decomposition (Links.obstacle_forces_global). Collective."""
        return self.links.obstacle_forces_global(comm, self.F, self.parity * Q * self.GS, self.GS, self.flag)

    def moments(self):
        """(rho, u) of the interior cells, pre-collision (lattice units). Local."""
        lx, ly, lz = (int(s) for s in self.sub.shape)
        rho = np.empty((lx, ly, lz))
        u = np.empty((lx, ly, lz, 3))
        kb.pull_moments(self.F, self.parity * Q * self.GS, np.array(self.shape), *self.g, self.flag,
                        boundaries.FLUID, rho, u)
        return rho, u
