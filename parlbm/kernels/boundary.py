"""Boundary kernels: fill the population slots of solid cells that fluid cells pull from.

With pull streaming, fluid cell x takes population q from cell y = x - c_q. When y is a wall
or obstacle, the slot (q, y) is written here before the stream-collide kernel, so the
kernel itself never branches on boundaries. Each slot is read by exactly one fluid cell,
so the links can be processed in parallel.

Link kinds (one per link, from the boundary id of the solid cell y):
  NO_SLIP   half-way bounce-back            f_q(x) = f*_qb(x)
  VELOCITY  moving wall / inflow (Ladd)     f_q(x) = f*_qb(x) + 6 w_q rho_w c_q . u_w   (rho_w = 1)
  FREE_SLIP specular reflection             f_q(x) = f*_qm(s), s = y + n, qm = q mirrored along n
  PRESSURE  anti-bounce-back                f_q(x) = -f*_qb(x) + 2 w_q rho_p (1 + 4.5 (c_q.u)^2 - 1.5 u.u)
  OUTFLOW   zero gradient                   f_q(x) = f*_q(s), s = y + n
(qb = opposite of q; n = inward normal of the face; links whose s is not fluid fall back
to no-slip.) F layout and cell numbering (x fastest): see codegen.py; `base` = 19 * G * copy.
"""
import numba
import numpy as np

from parlbm.flags import FLUID, GAS, INTERFACE, PARTICLE, SOLID
from parlbm.kernels.prefetch import prefetch_read, prefetch_write
from parlbm.lattice import C, OPPOSITE, W

NO_SLIP, VELOCITY, FREE_SLIP, PRESSURE, OUTFLOW = 0, 1, 2, 3, 4

_C = C.copy()
_OPP = OPPOSITE.copy()
_W = W.copy()


def sum_lines(indent: str, rho: str = "rho") -> list[str]:
    """Source lines: the density `rho` and the momentum jx, jy, jz of the locals f0..f18,
    summed in q order (adding 0 * f and multiplying by +-1 are exact: the bits of a loop over
    q). Shared by the unrolled kernels here and in kernels.freesurface."""
    out = [f"{indent}{rho} = " + " + ".join(f"f{q}" for q in range(19))]
    out += [f"{indent}j" + "xyz"[a] + " = 0.0 " + " ".join(("+ " if c > 0 else "- ") + f"f{q}"
                                                     for q, c in enumerate(C[:, a]) if c != 0) for a in range(3)]
    return out


def _unrolled_sources():
    """Source of cell_moments and cell_density, unrolled over q. The sums are those of a
    loop over q in order (adding 0 * f and multiplying by +-1 are exact: the same bits);
    unrolled, a kernel's independent cells overlap in the CPU instead of each waiting on a
    chain of 19 additions behind loop and index arithmetic (4-5x faster where cells are
    scattered)."""
    loads = [f"    f{q} = F[base + {q} * G + x]" for q in range(19)]
    rho, *mom = sum_lines("    ")
    moments = "\n".join(["def cell_moments(F, base, G, x):", *loads, rho, *mom, "    return rho, jx, jy, jz"])
    density = "\n".join(["def cell_density(F, base, G, x):", *loads, rho, "    return rho"])
    prefetch = "\n".join(["def prefetch_cell(F, base, G, x):",
                          *(f"    prefetch_read(F, base + {q} * G + x)" for q in range(19))])
    return moments + "\n\n\n" + density + "\n\n\n" + prefetch + "\n"


exec(_unrolled_sources())
cell_moments = numba.njit(inline="always")(cell_moments)  # noqa: F821
cell_moments.__doc__ = """(rho, jx, jy, jz): density and momentum of the populations of flat cell x in the copy
at `base` (summed in q order)."""
cell_density = numba.njit(inline="always")(cell_density)  # noqa: F821
prefetch_cell = numba.njit(inline="always")(prefetch_cell)  # noqa: F821
prefetch_cell.__doc__ = """Ask for the cache lines of the 19 populations of flat cell x in the copy at `base`
(kernels.prefetch): a kernel over scattered cells (the interface) calls it for a cell a few
ahead in its list, so that their loads overlap its work instead of waiting one cell at a time."""


@numba.njit(inline="always")
def own_velocity(F, base, G, x, gx, gy, gz):
    """(vx, vy, vz, 1.5 |v|^2): velocity of cell x from its post-collision populations (copy
    `base`; Guo: minus half the force rho g), for the gas links of an interface cell."""
    r0, jx, jy, jz = cell_moments(F, base, G, x)
    vx = (jx - 0.5 * r0 * gx) / r0
    vy = (jy - 0.5 * r0 * gy) / r0
    vz = (jz - 0.5 * r0 * gz) / r0
    return vx, vy, vz, 1.5 * (vx * vx + vy * vy + vz * vz)


@numba.njit(inline="always")
def _fill_near(flag, phi, y, own):
    # a solid or particle neighbour counts as the cell's own fill
    return own if flag[y] == SOLID or flag[y] == PARTICLE else phi[y]


# surface_plane, gas_link_density and gas_link are called at each of the 18 links of the
# unrolled interface kernels: as plain njit functions numba types and compiles them once and
# LLVM inlines them (inline="always" copied them 18 times into numba's IR: the interface
# kernels took 29 s to compile instead of 19; the same bits and speed, measured).
@numba.njit
def surface_plane(flag, phi, x, sx, sy, sz, gx, gy, gz):
    """The free surface through interface cell x as a plane, for the gas links' pressure
    (gas_link_density): returns (k, nx, ny, nz, d) with n the unit normal -grad phi (towards
    the gas; central differences, a solid neighbour counts as the cell's own fill), d the
    surface's distance from the centre along n, (phi - 1/2) max_i |n_i| (a plane through a unit
    cell leaving the fill phi behind it, to first order), and k = 3 g . n. k = 0 where phi has no
    gradient."""
    own = phi[x]
    nx = _fill_near(flag, phi, x - sx, own) - _fill_near(flag, phi, x + sx, own)
    ny = _fill_near(flag, phi, x - sy, own) - _fill_near(flag, phi, x + sy, own)
    nz = _fill_near(flag, phi, x - sz, own) - _fill_near(flag, phi, x + sz, own)
    n2 = nx * nx + ny * ny + nz * nz
    if n2 == 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    inv = 1.0 / np.sqrt(n2)
    nx *= inv
    ny *= inv
    nz *= inv
    d = (own - 0.5) * max(abs(nx), abs(ny), abs(nz))
    return 3.0 * (gx * nx + gy * ny + gz * nz), nx, ny, nz, d


@numba.njit
def gas_link_density(q, rho_gas, k, nx, ny, nz, d):
    """The density a gas link q of an interface cell is reconstructed at. The reconstruction
    imposes it half-way along the link, at -c_q / 2 from the cell centre; the gas pressure
    acts at the surface (surface_plane), so there the pressure is p_gas plus the hydrostatic
    rho g . n times the distance from the surface: rho_gas (1 + k (-c_q . n / 2 - d)). With
    rho_gas alone the surface would sit half a cell beyond whichever cell holds it, whatever
    its fill, and a slow surface (a yield-stress slump) would set into steps of one cell."""
    return rho_gas * (1.0 + k * (-0.5 * (_C[q, 0] * nx + _C[q, 1] * ny + _C[q, 2] * nz) - d))


@numba.njit
def gas_link(q, rho_gas, vx, vy, vz, usq, f_out):
    """The population a gas cell sends along q into an interface cell: f_eq_q + f_eq_qb at the
    gas density and the cell's velocity v (the odd terms cancel) minus f_out = f*_qb(x), the
    one the cell sends the other way (Koerner et al. 2005)."""
    cu = _C[q, 0] * vx + _C[q, 1] * vy + _C[q, 2] * vz
    return 2.0 * _W[q] * rho_gas * (1.0 + 4.5 * cu * cu - usq) - f_out


@numba.njit(cache=True)
def chunk_runs(run_len, nchunks, out):
    """Cuts 0 = out[0] < out[1] < ... < out[n - 1] = len(run_len) of the runs into at most
    `nchunks` chunks of about equal cell counts (a chunk ends at the first run whose
    cumulative length reaches the next 1/nchunks of the total). Returns n (1 without runs)."""
    nr = run_len.shape[0]
    if nr == 0:
        return 1
    total = 0
    for r in range(nr):
        total += run_len[r]
    n = 1
    cum = 0
    for r in range(nr):
        cum += run_len[r]
        if r + 1 < nr and cum * nchunks >= n * total:
            out[n] = r + 1
            n += 1
    out[n] = nr
    return n + 1


@numba.njit(cache=True)
def vector_runs(run_start, run_len, n, width, out_start, out_len):
    """The runs[:n] for a stream-collide kernel that is a pure function of its source copy
    (it may update a cell twice): a run longer than `width` cells whose length is not a
    multiple of it becomes its first width * (len // width) cells and its last `width` cells
    (overlapping), so that the kernel's vector loop (width cells a step) takes all of them and
    its scalar remainder loop none. Writes out_start, out_len (capacity 2 n); returns their
    count. A cell updated twice gets the same bits both times."""
    m = 0
    for r in range(n):
        s = run_start[r]
        ln = run_len[r]
        if ln > width and ln % width != 0:
            out_start[m] = s
            out_len[m] = ln - ln % width
            out_start[m + 1] = s + ln - width
            out_len[m + 1] = width
            m += 2
        else:
            out_start[m] = s
            out_len[m] = ln
            m += 1
    return m


@numba.njit(cache=True)
def shift_cells(src, d, out):
    """out = src - d where src >= 0, else src (a cell index or -1 for none)."""
    for t in range(src.shape[0]):
        v = src[t]
        out[t] = v - d if v >= 0 else v


@numba.njit(cache=True)
def plane_kind_counts(flag, kind_of, axis, out):
    """Adds to out[p, kind_of[flag]] one per interior cell of the ghosted flag field (3-D, x
    fastest) in its plane p along `axis` (0 .. interior width - 1): the load balancer's cell
    counts in one pass over the flags, with no temporary arrays. `kind_of`: int64, the kind
    of each flag value. Local."""
    nx, ny, nz = flag.shape
    for k in range(1, nz - 1):
        for j in range(1, ny - 1):
            if axis == 0:
                for i in range(1, nx - 1):
                    out[i - 1, kind_of[flag[i, j, k]]] += 1
            else:
                p = j - 1 if axis == 1 else k - 1
                for i in range(1, nx - 1):
                    out[p, kind_of[flag[i, j, k]]] += 1


@numba.njit(cache=True)
def flag_runs(flag, value, run_start, run_len):
    """Runs of consecutive `value` cells along x in the interior of the ghosted flag field
    (3-D, x fastest): flat start index and length, ordered by (k, j, i); the arrays of
    boundaries.fluid_runs, bit for bit, in a few hundred microseconds at 64^3. Writes
    run_start, run_len (capacity at least (nz - 2) (ny - 2) (nx // 2)); returns the number of
    runs and the number of cells in them."""
    nx, ny, nz = flag.shape
    n = 0
    cells = 0
    for k in range(1, nz - 1):
        for j in range(1, ny - 1):
            row = nx * (j + ny * k)
            i = 1
            while i < nx - 1:
                if flag[i, j, k] != value:
                    i += 1
                    continue
                s = i
                while i < nx - 1 and flag[i, j, k] == value:
                    i += 1
                run_start[n] = row + s
                run_len[n] = i - s
                cells += i - s
                n += 1
    return n, cells


@numba.njit(inline="always")
def _plane_links(flag, nx, ny, k, off, out_x, out_q, n, write):
    """The links (x, q) of interior plane k (see solid_link_counts) from index n of out_x,
    out_q (written when `write`); returns the index after them."""
    for j in range(1, ny - 1):
        row = nx * (j + ny * k)
        for i in range(1, nx - 1):
            x = row + i
            if flag[x] == SOLID:
                continue
            for q in range(1, 19):
                if flag[x - off[q]] == SOLID:
                    if write:
                        out_x[n] = x
                        out_q[n] = q
                    n += 1
    return n


@numba.njit(parallel=True, cache=True)
def solid_link_counts(flag, nx, ny, nz, off, counts, k0, k1):
    """counts[k] = the links (x, q) of plane k of a ghosted flag field (flat, x fastest), for
    the interior planes k0 <= k < k1: x a non-solid interior cell, q = 1..18 with x - off[q]
    solid (counts of the other planes are left as they are). Returns their total."""
    none = np.zeros(0, np.int64)
    for k in numba.prange(k0, k1):
        counts[k] = _plane_links(flag, nx, ny, k, off, none, none, 0, False)
    total = 0
    for k in range(k0, k1):
        total += counts[k]
    return total


@numba.njit(parallel=True, cache=True)
def solid_links(flag, nx, ny, nz, off, counts, out_x, out_q, k0, k1):
    """The links of solid_link_counts over planes k0 <= k < k1 into out_x, out_q, in cell
    order and, per cell, in direction order (counts: its per-plane counts)."""
    first = np.zeros(nz + 1, np.int64)
    for k in range(k0, k1):
        first[k + 1] = first[k] + counts[k]
    for k in numba.prange(k0, k1):
        _plane_links(flag, nx, ny, k, off, out_x, out_q, first[k], True)


@numba.njit(parallel=True, cache=True)
def link_bids(x, q, off, bid, out):
    """out[l] = bid of the solid cell link l pulls from, x[l] - off[q[l]]."""
    for l in numba.prange(x.size):
        out[l] = bid[x[l] - off[q[l]]]


@numba.njit(cache=True)
def other_links(x, q, bid, kind, off, strides, face_axis, face_inward, mirror, flag, src, qs,
                g_x, g_code, g_src, g_qs, g_cell_start):
    """For every link l (cell order, then direction): the source cell src[l] (s = y + n of a
    free-slip or outflow link whose solid cell y is on a face with inward normal n, when s is
    in the block and not solid; else -1) and the direction qs[l] it copies (mirrored along n
    for free slip, else q[l]). The links that are not no-slip, in the same order, into g_x,
    g_code (q + 32 kind + 256 bid, for fill_links), g_src, g_qs (capacity: their number), and
    where each cell's group of them starts into g_cell_start (capacity: their number + 1).
    Returns the number of cells with such links."""
    m = 0
    c = 0
    for l in range(x.size):
        k = kind[l]
        s = -1
        d = q[l]
        if k == FREE_SLIP or k == OUTFLOW:
            b = bid[l]
            a = face_axis[b]
            t = x[l] - off[q[l]] + face_inward[b] * strides[a]
            if t >= 0 and t < flag.size and flag[t] != SOLID:
                s = t
            if k == FREE_SLIP:
                d = mirror[q[l], a]
        src[l] = s
        qs[l] = d
        if k != NO_SLIP:
            if m == 0 or x[l] != g_x[m - 1]:
                g_cell_start[c] = m
                c += 1
            g_x[m] = x[l]
            g_code[m] = q[l] + 32 * k + 256 * bid[l]
            g_src[m] = s
            g_qs[m] = d
            m += 1
    g_cell_start[c] = m
    return c


@numba.njit(cache=True)
def no_slip_runs(x, q, kind, bid, first_obstacle, run_q, run_start, run_len):
    """The no-slip links (kind[l] == NO_SLIP; in cell order, then direction: x ascending for
    each q) as runs of consecutive cells per direction: those of the walls (bid[l] <
    first_obstacle) direction by direction, then those of the obstacles: run_q, run_start,
    run_len (capacity: the links). Returns (runs, the walls' runs)."""
    last = np.full(38, -2, np.int64)  # the last cell of each (class, direction)'s open run
    cnt = np.zeros(38, np.int64)  # runs of each
    for l in range(x.size):
        if kind[l] == NO_SLIP:
            d = q[l] + (19 if bid[l] >= first_obstacle else 0)
            if x[l] != last[d] + 1:
                cnt[d] += 1
            last[d] = x[l]
    first = np.zeros(39, np.int64)
    for d in range(38):
        first[d + 1] = first[d] + cnt[d]
    pos = first[:38].copy() - 1
    last[:] = -2
    for l in range(x.size):
        if kind[l] == NO_SLIP:
            d = q[l] + (19 if bid[l] >= first_obstacle else 0)
            if x[l] != last[d] + 1:
                pos[d] += 1
                run_q[pos[d]] = q[l]
                run_start[pos[d]] = x[l]
                run_len[pos[d]] = 0
            run_len[pos[d]] += 1
            last[d] = x[l]
    return first[38], first[19]


@numba.njit(cache=True)
def slip_runs(x, code, src, qs, cell_start, run_q, run_qs, run_start, run_len, run_soff, cell_other):
    """no_slip_runs for the free-slip links with a source cell (kind FREE_SLIP in code =
    q + 32 kind + 256 bid, src >= 0) of the per-cell link groups (cell c: links
    cell_start[c] <= l < cell_start[c + 1], in cell order, then direction): runs of
    consecutive cells per direction whose source cells (at the offset run_soff = src - x)
    and mirrored directions qs are the same along the run, into run_q, run_qs, run_start,
    run_len, run_soff (capacity: the links), direction by direction. cell_other[c] = 1 where
    cell c has other links, else 0. Returns the number of runs."""
    last = np.full(19, -2, np.int64)  # the last cell of each direction's open run
    lqs = np.full(19, -1, np.int64)
    lsoff = np.zeros(19, np.int64)
    cnt = np.zeros(19, np.int64)
    for c in range(cell_start.shape[0] - 1):
        o = 0
        for l in range(cell_start[c], cell_start[c + 1]):
            if ((code[l] >> 5) & 7) != FREE_SLIP or src[l] < 0:
                o = 1
                continue
            d = code[l] & 31
            if x[l] != last[d] + 1 or qs[l] != lqs[d] or src[l] - x[l] != lsoff[d]:
                cnt[d] += 1
            last[d], lqs[d], lsoff[d] = x[l], qs[l], src[l] - x[l]
        cell_other[c] = o
    first = np.zeros(20, np.int64)
    for d in range(19):
        first[d + 1] = first[d] + cnt[d]
    pos = first[:19].copy() - 1
    last[:] = -2
    lqs[:] = -1
    for l in range(x.size):
        if ((code[l] >> 5) & 7) != FREE_SLIP or src[l] < 0:
            continue
        d = code[l] & 31
        if x[l] != last[d] + 1 or qs[l] != lqs[d] or src[l] - x[l] != lsoff[d]:
            pos[d] += 1
            run_q[pos[d]] = d
            run_qs[pos[d]] = qs[l]
            run_start[pos[d]] = x[l]
            run_soff[pos[d]] = src[l] - x[l]
            run_len[pos[d]] = 0
        run_len[pos[d]] += 1
        last[d], lqs[d], lsoff[d] = x[l], qs[l], src[l] - x[l]
    return first[19]


@numba.njit(inline="always")
def _row_span(start, length, nx, row_lo, row_hi):
    """The part [a, b) of the cells start .. start + length - 1 (one row along x) between
    row_lo and row_hi of their row (flat cells; a >= b: none)."""
    row = start // nx
    a = max(start, row_lo[row])
    b = min(start + length, row_hi[row])
    return a, b


@numba.njit(parallel=True, cache=True)
def fill_no_slip_runs(F, base, G, run_q, run_start, run_len, chunk, off, clipped, row_lo, row_hi, nx):
    """No-slip bounce-back by runs: for run r, the link cells x = run_start[r] + t (t <
    run_len[r]) all have a no-slip link in direction q = run_q[r], and the solid slot
    (q, x - c_q) of copy `base` gets f*_qb(x). off[q] is the flat offset of c_q. A wall
    normal to y or z gives runs as long as the block, so this is a plain copy; fill_links does
    the other kinds. Each slot is written once; threads take chunks of runs [chunk[c],
    chunk[c + 1]) of about equal link counts. A run lies in one row of cells along x (row
    j + ny k: flat index // nx); of the runs r < `clipped` only the cells x with row_lo <= x
    < row_hi of the row are filled (a free surface sets these to the span of the row's fluid
    and interface cells, kernels.freesurface.runs_and_interface: nobody pulls the solid
    slots of gas cells); the others whole. Particle cells get theirs too: nobody pulls them."""
    for c in numba.prange(chunk.shape[0] - 1):
        for r in range(chunk[c], chunk[c + 1]):
            if r < clipped:
                a, b = _row_span(run_start[r], run_len[r], nx, row_lo, row_hi)
            else:
                a, b = run_start[r], run_start[r] + run_len[r]
            q = run_q[r]
            dst = base + q * G - off[q]
            src = base + _OPP[q] * G
            for x in range(a, b):
                F[dst + x] = F[src + x]


@numba.njit(parallel=True, cache=True)
def fill_slip_runs(F, base, G, run_q, run_qs, run_start, run_len, run_soff, chunk, off, flag, row_lo, row_hi,
                   nx):
    """Free-slip links by runs (slip_runs), of the cells x between row_lo and row_hi of
    their row (fill_no_slip_runs): the solid slot (q, x - c_q) of copy `base` gets f_qs(s)
    of the source cell s = x + run_soff when s is fluid or interface now, else f*_qb(x)
    (no-slip), as fill_links does for a fluid cell. fill_links runs after it for the
    interface cells, whose free-slip links exchange mass and may be reconstructed from the
    gas (the values written here are then replaced); gas and particle cells in the span get
    values nobody pulls."""
    for c in numba.prange(chunk.shape[0] - 1):
        for r in range(chunk[c], chunk[c + 1]):
            a, b = _row_span(run_start[r], run_len[r], nx, row_lo, row_hi)
            q = run_q[r]
            soff = run_soff[r]
            dst = base + q * G - off[q]
            mirrored = base + run_qs[r] * G + soff
            bounced = base + _OPP[q] * G
            for x in range(a, b):
                f = flag[x + soff]
                if f == FLUID or f == INTERFACE:
                    F[dst + x] = F[mirrored + x]
                else:
                    F[dst + x] = F[bounced + x]


@numba.njit(parallel=True, cache=True)
def fill_links(F, base, G, sx, sy, sz, cells, cell_start, link_x, link_code, link_src, link_qs, wall_u, wall_rho,
               flag, fs, wall_dm, phi, rho_gas, gx, gy, gz):
    """Reads F copy at `base` (fluid cells), flag (flat; a free-slip / outflow source that is
    not liquid now falls back to no-slip); writes the solid slots (q, x - c_q) of that copy,
    for the link cells c listed in `cells` (all of them; in a free-surface run the fluid and
    interface ones, which kernels.freesurface.runs_and_interface lists). The links of cell c
    are link_x[cell_start[c]:cell_start[c + 1]]; link_code = q + 32 kind + 256 boundary id
    (one load per link). Links.fill passes the links other than no-slip ones here
    (fill_no_slip_runs takes those).

    Free surface (fs true; otherwise wall_dm, phi are not touched): a free-slip link of an
    interface cell whose source is gas is the mirror image of a gas link and is reconstructed
    like one (gas_link at gas_link_density, as in kernels.freesurface.interface_exchange).
    wall_dm[x] of each interface cell with links is
    set to the mass its wall links bring in for the next streaming: what enters minus what
    leaves, for a free-slip link from an interface source weighted by the mean fill (the
    mirror image of an interface-interface link); 0 through no-slip and gas-sourced links.
    The pair (x, s) of a free-slip link exchanges exactly opposite amounts."""
    n = cells.shape[0]
    for t in numba.prange(n):
        c = cells[t]
        if t + 8 < n:  # the loads of a later cell overlap this one's work (scattered cells)
            ca = cells[t + 8]
            for l in range(cell_start[ca], cell_start[ca + 1]):
                q = link_code[l] & 31
                prefetch_read(F, base + _OPP[q] * G + link_x[l])
                prefetch_write(F, base + q * G + link_x[l] - (_C[q, 0] * sx + _C[q, 1] * sy + _C[q, 2] * sz))
        x0 = link_x[cell_start[c]]
        fx = flag[x0]
        if fx != FLUID and fx != INTERFACE:  # gas or particle: nobody pulls through these links now
            continue
        interface = fs and fx == INTERFACE
        dm = 0.0
        # The velocity and surface plane of an interface cell, for a gas-sourced free-slip
        # link only: computed at its first such link (none in a box with no-slip walls).
        plane = False
        vx = vy = vz = usq = k = nx = ny = nz = d = 0.0
        for l in range(cell_start[c], cell_start[c + 1]):
            x = link_x[l]
            code = link_code[l]
            q = code & 31
            kind = (code >> 5) & 7
            b = code >> 8
            qb = _OPP[q]
            y = x - (_C[q, 0] * sx + _C[q, 1] * sy + _C[q, 2] * sz)
            fstar = F[base + qb * G + x]
            val = fstar
            if kind == VELOCITY:
                cu = _C[q, 0] * wall_u[b, 0] + _C[q, 1] * wall_u[b, 1] + _C[q, 2] * wall_u[b, 2]
                val = fstar + 6.0 * _W[q] * cu
            elif kind == FREE_SLIP or kind == OUTFLOW:
                s = link_src[l]
                if s >= 0 and (flag[s] == FLUID or flag[s] == INTERFACE):
                    val = F[base + link_qs[l] * G + s]
                    if interface and kind == FREE_SLIP and flag[s] == INTERFACE:
                        dm += 0.5 * (phi[x] + phi[s]) * (val - fstar)
                        F[base + q * G + y] = val
                        continue
                elif interface and kind == FREE_SLIP and s >= 0 and flag[s] == GAS:
                    if not plane:
                        vx, vy, vz, usq = own_velocity(F, base, G, x0, gx, gy, gz)
                        k, nx, ny, nz, d = surface_plane(flag, phi, x0, sx, sy, sz, gx, gy, gz)
                        plane = True
                    F[base + q * G + y] = gas_link(q, gas_link_density(q, rho_gas, k, nx, ny, nz, d), vx, vy, vz,
                                                   usq, fstar)
                    continue
            elif kind == PRESSURE:
                rho, jx, jy, jz = cell_moments(F, base, G, x)
                ux = jx / rho
                uy = jy / rho
                uz = jz / rho
                cu = _C[q, 0] * ux + _C[q, 1] * uy + _C[q, 2] * uz
                val = -fstar + 2.0 * _W[q] * wall_rho[b] * (1.0 + 4.5 * cu * cu - 1.5 * (ux * ux + uy * uy + uz * uz))
            F[base + q * G + y] = val
            dm += val - fstar
        if interface:
            wall_dm[x0] = dm


@numba.njit(inline="always")
def _link_momentum(F, base, G, sx, sy, sz, x, q, flag, fs, rho_gas):
    """Momentum link (x, q) moves into the solid along c_qb: f*_qb(x) + f_q(y); with a free
    surface (fs) relative to the gas pressure, and 0 from a gas cell (see link_forces) and from
    a particle cell (its wall links are kept for when the particle has moved on)."""
    if (fs and flag[x] == GAS) or flag[x] == PARTICLE:
        return 0.0
    y = x - (_C[q, 0] * sx + _C[q, 1] * sy + _C[q, 2] * sz)
    m = F[base + _OPP[q] * G + x] + F[base + q * G + y]
    if fs:
        m -= 2.0 * _W[q] * rho_gas
    return m


@numba.njit(cache=True)
def link_forces(F, base, G, sx, sy, sz, link_x, link_q, link_bid, first, nbid, flag, fs, rho_gas, out):
    """Momentum exchange on links with boundary id >= first: out[b] += (f*_qb(x) + f_q(y)) c_qb.

    Reads F copy at `base` after fill_links, flag (flat). Writes out (nbid, 3), zeroed first.
    The force is the one the fluid exerts on the solid (lattice units). Serial, in link order:
    the sum is deterministic on one rank (link_momentum gives the terms, for sums that are the
    same on any decomposition).

    Free surface (fs true): the force relative to the gas pressure (rho_gas), the one the flow
    exerts: each link of a liquid cell gives (f*_qb(x) + f_q(y) - 2 w_q rho_gas) c_qb, one of a
    gas cell nothing. A gas cell's populations are not the gas's (zero, or what the cell held
    when it emptied) and nobody fills its solid slots, so they must not be read; and with the
    lattice's absolute pressure a wet face would carry rho c_s^2 against nothing on the dry
    faces (a cube half immersed in water at rest felt 599 times its buoyancy).
    """
    out[:] = 0.0
    for l in range(link_x.shape[0]):
        b = link_bid[l]
        if b < first:
            continue
        q = link_q[l]
        qb = _OPP[q]
        m = _link_momentum(F, base, G, sx, sy, sz, link_x[l], q, flag, fs, rho_gas)
        out[b, 0] += m * _C[qb, 0]
        out[b, 1] += m * _C[qb, 1]
        out[b, 2] += m * _C[qb, 2]


@numba.njit(cache=True)
def link_momentum(F, base, G, sx, sy, sz, link_x, link_q, links, flag, fs, rho_gas, out):
    """out[t] = the momentum link links[t] moves into the solid along c_qb (the terms of
    link_forces, for an exact sum over ranks)."""
    for t in range(links.shape[0]):
        l = links[t]
        out[t] = _link_momentum(F, base, G, sx, sy, sz, link_x[l], link_q[l], flag, fs, rho_gas)


@numba.njit(inline="always")
def _rho_u(F, base, G, n, fl, fluid, sy, sz, gx, gy, gz):
    """Density and velocity of cell n with flag fl (pull_moments' rule): a fluid cell from
    the populations streamed into it, u = (sum f c + rho g / 2) / rho; an interface cell
    (flag 2) from its own post-collision populations, u = (sum f* c - rho g / 2) / rho (its
    gas slots are stale); any other cell rho = 0, u = 0."""
    if fl == 2:
        rho, jx, jy, jz = cell_moments(F, base, G, n)
        return rho, (jx - 0.5 * rho * gx) / rho, (jy - 0.5 * rho * gy) / rho, (jz - 0.5 * rho * gz) / rho
    if fl != fluid:
        return 0.0, 0.0, 0.0, 0.0
    rho = 0.0
    jx = 0.0
    jy = 0.0
    jz = 0.0
    for q in range(19):
        fq = F[base + q * G + n - (_C[q, 0] + _C[q, 1] * sy + _C[q, 2] * sz)]
        rho += fq
        jx += fq * _C[q, 0]
        jy += fq * _C[q, 1]
        jz += fq * _C[q, 2]
    return rho, (jx + 0.5 * rho * gx) / rho, (jy + 0.5 * rho * gy) / rho, (jz + 0.5 * rho * gz) / rho


@numba.njit(parallel=True, cache=True)
def pull_moments(F, base, shape, gx, gy, gz, flag, fluid, rho_out, u_out):
    """Macroscopic density and velocity (Guo: u = (sum f c + rho g / 2) / rho) of the populations
    streamed into each interior cell (pre-collision). Reads F copy at `base`, flag (ghosted).
    Writes rho_out (lx, ly, lz) and u_out (lx, ly, lz, 3) for interior cells; non-fluid cells
    get rho = 0, u = 0. Interface cells (flag 2) use their own post-collision populations:
    u = (sum f* c - rho g / 2) / rho."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    G = F.shape[0] // 38  # the copy stride (codegen.layout)
    sy = nx
    sz = nx * ny
    for k in numba.prange(1, nz - 1):
        for j in range(1, ny - 1):
            for i in range(1, nx - 1):
                rho, ux, uy, uz = _rho_u(F, base, G, i + j * sy + k * sz, flag[i, j, k], fluid, sy, sz, gx, gy, gz)
                rho_out[i - 1, j - 1, k - 1] = rho
                u_out[i - 1, j - 1, k - 1, 0] = ux
                u_out[i - 1, j - 1, k - 1, 1] = uy
                u_out[i - 1, j - 1, k - 1, 2] = uz


@numba.njit(parallel=True, cache=True)
def runaway_cells(F, base, shape, gx, gy, gz, flag, fluid, limit, first, rho_at, speed_at):
    """The stability check of pull_moments' density and velocity without storing them: for
    each interior plane k, the cell (i, j) first in (i, j) order whose rho or speed |u| is
    not finite or whose speed exceeds `limit` (non-fluid, non-interface cells have rho = 0,
    u = 0): first[k] = i (ny - 2) + j (interior indices), -1 if none; rho_at[k], speed_at[k]
    its values. Returns nothing; the caller takes the plane with the smallest first."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    G = F.shape[0] // 38
    sy = nx
    sz = nx * ny
    for k in numba.prange(1, nz - 1):
        best = -1
        br = 0.0
        bs = 0.0
        for j in range(1, ny - 1):
            for i in range(1, nx - 1):
                fl = flag[i, j, k]
                if fl != fluid and fl != 2:
                    continue
                rho, ux, uy, uz = _rho_u(F, base, G, i + j * sy + k * sz, fl, fluid, sy, sz, gx, gy, gz)
                speed = np.sqrt(ux * ux + uy * uy + uz * uz)
                if np.isfinite(rho) and np.isfinite(speed) and not speed > limit:
                    continue
                key = (i - 1) * (ny - 2) + (j - 1)
                if best < 0 or key < best:
                    best = key
                    br = rho
                    bs = speed
        first[k] = best
        rho_at[k] = br
        speed_at[k] = bs


@numba.njit(parallel=True, cache=True)
def set_equilibrium(F, base, shape, flag, fluid, rho, u):
    """Writes F copy at `base` = f_eq(rho, u) for fluid and interface (flag 2) cells of the
    ghosted block. rho (ghosted shape), u (ghosted shape + (3,))."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    G = F.shape[0] // 38  # the copy stride (codegen.layout)
    for k in numba.prange(nz):
        for j in range(ny):
            for i in range(nx):
                if flag[i, j, k] != fluid and flag[i, j, k] != INTERFACE:
                    continue
                n = i + nx * (j + ny * k)
                r = rho[i, j, k]
                ux = u[i, j, k, 0]
                uy = u[i, j, k, 1]
                uz = u[i, j, k, 2]
                usq = 1.5 * (ux * ux + uy * uy + uz * uz)
                for q in range(19):
                    cu = _C[q, 0] * ux + _C[q, 1] * uy + _C[q, 2] * uz
                    F[base + q * G + n] = _W[q] * r * (1.0 + 3.0 * cu + 4.5 * cu * cu - usq)


INFLOW_EXP = 50  # open_link_flux quantises each link's mass to multiples of 2^-50 (lattice density)


@numba.njit(cache=True)
def open_link_flux(F, base, G, sx, sy, sz, link_x, link_q, open_links, flag):
    """Mass that the next streaming brings in through the listed (open-face) links: the sum of
    f_q(y) - f*_qb(x) (what enters from the face minus what leaves into it), as a fixed-point
    integer in units of 2^-INFLOW_EXP, returned as (hi, lo) with the sum hi 2^26 + lo. Integer
    sums are exact in any order, so the total over ranks and steps does not depend on the
    decomposition. Reads F copy `base` after fill_links, flag. Serial."""
    hi = np.int64(0)
    lo = np.int64(0)
    scale = 2.0 ** INFLOW_EXP
    for t in range(open_links.shape[0]):
        l = open_links[t]
        x = link_x[l]
        if flag[x] != FLUID and flag[x] != INTERFACE:  # fluid and interface cells (m; interface_exchange)
            continue
        q = link_q[l]
        y = x - (_C[q, 0] * sx + _C[q, 1] * sy + _C[q, 2] * sz)
        v = np.int64(np.rint((F[base + q * G + y] - F[base + _OPP[q] * G + x]) * scale))
        h = v >> 26
        hi += h
        lo += v - (h << 26)
    return hi, lo
