"""Fluid-particle coupling kernels: mapping of particles onto the lattice, moving bounce-back
links, momentum exchange, covered and uncovered cells, lubrication.

Conventions (those of kernels.boundary and kernels.codegen):
- F holds two population copies; population q of flat cell x of copy `base` (= 19 G copy) is
  F[base + q G + x]; cells of the ghosted block are numbered x = i + nx (j + ny k) (x fastest).
  The current copy holds post-collision populations f* of the fluid cells.
- Pull streaming: fluid cell x takes population q from y = x - c_q. When y is a particle cell,
  the slot (q, y) is written by fill_moving_links before the stream-collide pulls it.
- Positions are in lattice units of the global grid: global cell (I, J, K) is centred at
  (I + 1/2, J + 1/2, K + 1/2). Local cell l of the ghosted block is global cell lo + l, so
  its centre is lo + l + 1/2 (lo = subdomain start - 1).
- `period` (3,): the global lattice length of each periodic axis, 0 for the others. Lever
  arms r = point - particle centre are taken as the nearest periodic image (a particle is
  smaller than half the domain).
- Cell flags are parlbm.flags: a mapped cell becomes PARTICLE, an uncovered one FLUID.
Kernels are pure functions of arrays and bounds; they allocate nothing large.
"""
import math

import numba
import numpy as np

from parlbm.flags import FLUID, GAS, INTERFACE, PARTICLE
from parlbm.kernels.boundary import cell_density, cell_moments
from parlbm.kernels.prefetch import prefetch_read, prefetch_write
from parlbm.lattice import C, OPPOSITE, W

_C = C.copy()
_OPP = OPPOSITE.copy()
_W = W.copy()


@numba.njit(inline="always")
def _cell_ijk(x, nx, ny):
    k = x // (nx * ny)
    r = x - k * nx * ny
    j = r // nx
    return r - j * nx, j, k


@numba.njit(inline="always")
def _nearest(d, period):
    if period > 0.0:
        return d - period * np.rint(d / period)
    return d


@numba.njit(inline="always")
def _surface_velocity(p, bx, by, bz, px, pv, pw, period):
    """(rx, ry, rz, ux, uy, uz): lever arm r = b - X_p (nearest image) and the rigid-body
    velocity v + omega x r of particle p at point b."""
    rx = _nearest(bx - px[p, 0], period[0])
    ry = _nearest(by - px[p, 1], period[1])
    rz = _nearest(bz - px[p, 2], period[2])
    ux = pv[p, 0] + pw[p, 1] * rz - pw[p, 2] * ry
    uy = pv[p, 1] + pw[p, 2] * rx - pw[p, 0] * rz
    uz = pv[p, 2] + pw[p, 0] * ry - pw[p, 1] * rx
    return rx, ry, rz, ux, uy, uz


@numba.njit(cache=True)
def component_images(cen, crad, cpar, m, px, period, lo, dims, out_c, out_r, out_p, out_o):
    """The component spheres cen[:m] (world centres, lattice units; kernels.dem.component_positions),
    radii crad and parent rows cpar of particles with centres px (n, 3), and their periodic
    images (shifts 0, -L, +L on each axis with period L > 0, after wrapping the parent's
    centre into [0, L)) whose box meets the ghosted block [lo, lo + dims): out_c (shifted
    centres), out_r, out_p, out_o (offset from the parent's centre), in component order then
    shift order. Capacity: 27 m. Returns their count."""
    sh = np.zeros((3, 3))
    ns = np.ones(3, np.int64)
    for a in range(3):
        if period[a] > 0.0:
            sh[a, 1] = -period[a]
            sh[a, 2] = period[a]
            ns[a] = 3
    wc = np.empty(3)
    n = 0
    for i in range(m):
        p = cpar[i]
        r = crad[i]
        for a in range(3):
            L = period[a]
            wc[a] = cen[i, a] + (-L * math.floor(px[p, a] / L) if L > 0.0 else 0.0)
        for a0 in range(ns[0]):
            cx = wc[0] + sh[0, a0]
            if not (cx + r > lo[0] and cx - r < lo[0] + dims[0]):
                continue
            for a1 in range(ns[1]):
                cy = wc[1] + sh[1, a1]
                if not (cy + r > lo[1] and cy - r < lo[1] + dims[1]):
                    continue
                for a2 in range(ns[2]):
                    cz = wc[2] + sh[2, a2]
                    if not (cz + r > lo[2] and cz - r < lo[2] + dims[2]):
                        continue
                    out_c[n, 0] = cx
                    out_c[n, 1] = cy
                    out_c[n, 2] = cz
                    out_r[n] = r
                    out_p[n] = p
                    for a in range(3):
                        out_o[n, a] = cen[i, a] - px[p, a]
                    n += 1
    return n


@numba.njit(cache=True)
def map_cells(cx, cr, cp, co, lo, shape, flag, pid, stamp, epoch, old_cells, n_old,
              new_cells, surf_cells, surf_r, tcell, cov_cells, cov_p, unc_cells, unc_p, fs, cov_f, own_cells):
    """Mark the cells of the ghosted block whose centre lies strictly inside a component sphere.

    Reads: cx (m, 3) component centres (global lattice coordinates; periodic images are
    separate entries, already shifted by the caller), cr (m,) radii, cp (m,) owning particle
    index, co (m, 3) the component's offset from its particle's centre, lo (3,) global index of
    local cell 0, shape (3,) ghosted shape, old_cells[:n_old]
    (the particle cells of the previous map). Writes: flag (flat uint8), pid (flat: particle
    index of each particle cell, -1 elsewhere), stamp (flat int32: epoch for the cells of this
    map, -epoch for the cells it uncovered), new_cells (the particle cells now, in component
    order then k, j, i), surf_cells (those of them that may have a neighbour outside the
    particle: centre at least r - sqrt 2 from the centre of the component that took the
    cell; deeper ones have all 18 neighbours inside that component) with their centre
    relative to the particle's centre in surf_r (the image the component belongs to: no wrap
    needed) and their index in surf_cells in tcell (G,) int32 (other cells' entries are left
    as they are: fill_and_force reads those of the particle cells next to liquid cells, which
    are surface cells), cov_cells/cov_p (cells
    that were FLUID, now PARTICLE, and their particle), unc_cells/unc_p (cells of the
    previous map no sphere covers now, now FLUID, and the particle that left them),
    own_cells (the particle cells whose particle index changed). Returns (n_new, n_surf,
    n_cov, n_unc, n_own).

    Only FLUID and PARTICLE cells are taken (walls, obstacles and, for now, free-surface
    interface and gas cells are left alone). A cell inside two components keeps the first
    (component order). Cost: the bounding box of each component plus the old cells.
    Capacity: new_cells, cov_* and own_cells must hold the sum of the components' box volumes
    (the caller sizes them), unc_* n_old.
    """
    nx, ny, nz = shape[0], shape[1], shape[2]
    n_new = 0
    n_surf = 0
    n_cov = 0
    n_own = 0
    for c in range(cx.shape[0]):
        r = cr[c]
        r2 = r * r
        deep = r - math.sqrt(2.0)
        deep2 = deep * deep if deep > 0.0 else -1.0
        p = cp[c]
        # local l is inside along axis a when |lo + l + 0.5 - x| < r
        i0 = max(0, int(math.ceil(cx[c, 0] - r - 0.5 - lo[0])))
        i1 = min(nx - 1, int(math.floor(cx[c, 0] + r - 0.5 - lo[0])))
        j0 = max(0, int(math.ceil(cx[c, 1] - r - 0.5 - lo[1])))
        j1 = min(ny - 1, int(math.floor(cx[c, 1] + r - 0.5 - lo[1])))
        k0 = max(0, int(math.ceil(cx[c, 2] - r - 0.5 - lo[2])))
        k1 = min(nz - 1, int(math.floor(cx[c, 2] + r - 0.5 - lo[2])))
        for k in range(k0, k1 + 1):
            dz = lo[2] + k + 0.5 - cx[c, 2]
            for j in range(j0, j1 + 1):
                dy = lo[1] + j + 0.5 - cx[c, 1]
                for i in range(i0, i1 + 1):
                    dx = lo[0] + i + 0.5 - cx[c, 0]
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 >= r2:
                        continue
                    x = i + nx * (j + ny * k)
                    if stamp[x] == epoch:
                        continue
                    f = flag[x]
                    if f != FLUID and f != PARTICLE and not (fs and (f == INTERFACE or f == GAS)):
                        continue
                    stamp[x] = epoch
                    new_cells[n_new] = x
                    n_new += 1
                    if d2 >= deep2:
                        surf_cells[n_surf] = x
                        surf_r[n_surf, 0] = dx + co[c, 0]
                        surf_r[n_surf, 1] = dy + co[c, 1]
                        surf_r[n_surf, 2] = dz + co[c, 2]
                        tcell[x] = n_surf
                        n_surf += 1
                    if f != PARTICLE:
                        cov_cells[n_cov] = x
                        cov_p[n_cov] = p
                        cov_f[n_cov] = f
                        n_cov += 1
                        flag[x] = PARTICLE
                    elif pid[x] != p:
                        own_cells[n_own] = x
                        n_own += 1
                    pid[x] = p
    n_unc = 0
    for t in range(n_old):
        x = old_cells[t]
        if stamp[x] != epoch:
            unc_cells[n_unc] = x
            unc_p[n_unc] = pid[x]
            n_unc += 1
            pid[x] = -1
            flag[x] = FLUID
            stamp[x] = -epoch
    return n_new, n_surf, n_cov, n_unc, n_own


FIRST = 32  # added to link_q on the first link of a group (add_links)
QMASK = 31


@numba.njit(inline="always")
def _offsets(nx, ny):
    off = np.empty(19, np.int64)
    for q in range(19):
        off[q] = _C[q, 0] + _C[q, 1] * nx + _C[q, 2] * nx * ny
    return off


@numba.njit(inline="always")
def _inverse(period):
    """1 / period on the periodic axes, 0 on the others (for _lever)."""
    inv = np.zeros(3)
    for a in range(3):
        if period[a] > 0.0:
            inv[a] = 1.0 / period[a]
    return inv


@numba.njit(inline="always")
def _lever(x, nx, sxy, lo, period, inv, px, p):
    """(rx, ry, rz): the centre of local cell x relative to the centre of particle p (nearest
    periodic image; inv = _inverse(period)). The cell's (i, j, k) by floating-point division
    (an integer division costs more than the rest of a group in fill_and_force): exact, the
    quotients being at least 0.5 / sxy from an integer and the products' error below
    2^-52 (x + 1) / sxy."""
    k = np.int64((x + 0.5) * (1.0 / sxy))
    r = x - k * sxy
    j = np.int64((r + 0.5) * (1.0 / nx))
    i = r - j * nx
    dx = lo[0] + i + 0.5 - px[p, 0]
    dy = lo[1] + j + 0.5 - px[p, 1]
    dz = lo[2] + k + 0.5 - px[p, 2]
    # _nearest with 1 / period given (0 off the periodic axes): the same where |d| is not
    # within rounding of half a period
    return (dx - period[0] * np.rint(dx * inv[0]), dy - period[1] * np.rint(dy * inv[1]),
            dz - period[2] * np.rint(dz * inv[2]))


@numba.njit(inline="always")
def _liquid(f, fs):
    return f == FLUID or f == INTERFACE or (fs and f == GAS)


@numba.njit(cache=True)
def touch_cells(seeds, n_seeds, shape, mark, epoch, touched, miss_y, miss_q, n_miss):
    """The first part of remaking links (add_links, merge_links): mark the cells whose links
    or missing faces may have changed since they were made, the seed cells seeds[:n_seeds]
    (cells that changed their flag or particle) and their 18 neighbours within the ghosted
    block (mark[z] = epoch; mark int32 (G,) scratch, no cell holding epoch before), list them
    in touched, and remove the missing faces of marked cells, keeping the others in their
    order (in place). Returns (cells touched, faces kept); with more cells than touched holds,
    the list is short and the faces are left: mark again with a new epoch and a larger list."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    cap = touched.shape[0]
    nt = 0
    for s in range(n_seeds):
        y = seeds[s]
        i, j, k = _cell_ijk(y, nx, ny)
        for q in range(19):
            z = _neighbour(y, i, j, k, q, nx, ny, nz, 0) if q > 0 else y
            if z >= 0 and mark[z] != epoch:
                mark[z] = epoch
                if nt < cap:
                    touched[nt] = z
                nt += 1
    if nt > cap:
        return nt, n_miss
    u = 0
    for l in range(n_miss):
        if mark[miss_y[l]] != epoch:
            miss_y[u] = miss_y[l]
            miss_q[u] = miss_q[l]
            u += 1
    return nt, u


@numba.njit(cache=True)
def add_links(touched, n_touched, flag, pid, shape, fs, link_x, link_q, n_links, miss_y, miss_q, n_miss):
    """Moving bounce-back links and missing faces of the cells touched[:n_touched] (after
    touch_cells removed the faces they had), appended after the first n_links links and n_miss
    faces.

    Links: for an interior fluid cell x (FLUID or INTERFACE; with a free surface, `fs`, also
    GAS: the surface moves past a particle without a change of its cells, and fill_and_force
    skips the links of the cells that are gas at each step) and each direction q whose cell
    y = x - c_q is a particle cell of this map (pid >= 0; it may be a ghost cell), the link
    (x, q): x pulls q from the particle slot (q, y). A link is 9 bytes (x int64, q int8); its
    particle is pid[y], its lever arm comes from the cells' positions (fill_and_force). The
    links of one fluid cell are ordered by particle, then q: the links of one fluid cell and
    one particle (a group) are consecutive, in a fixed order, and the first link of a group
    has FIRST added to its q (q = link_q & QMASK). fill_and_force sums a group in floating
    point and rounds the sum to fixed point once: a fluid cell is on one rank, so the sums
    do not depend on the decomposition, nor on the order of the groups in the list.

    Missing faces (y, q) of an interior particle cell y: x = y + c_q is neither a liquid cell
    nor a cell of y's particle (a wall, an obstacle or another particle the particle
    touches; see missing_faces).

    Writes the arrays up to their capacities; returns the numbers of links and faces (more
    than a capacity: grow the arrays, keeping the first n_links and n_miss, and call again)."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    off = _offsets(nx, ny)
    cap = link_x.shape[0]
    mcap = miss_y.shape[0]
    m = n_links
    nm = n_miss
    qs = np.empty(18, np.int64)  # one fluid cell's links: q, particle
    ps = np.empty(18, np.int64)
    for s in range(n_touched):
        x = touched[s]
        i, j, k = _cell_ijk(x, nx, ny)
        if i < 1 or i > nx - 2 or j < 1 or j > ny - 2 or k < 1 or k > nz - 2:
            continue  # a ghost cell: its links and faces are its owner's
        f = flag[x]
        if _liquid(f, fs):
            n_here = 0
            p_lo = np.int64(1 << 62)
            p_hi = np.int64(-1)
            for q in range(1, 19):
                p = np.int64(pid[x - off[q]])
                if p < 0:
                    continue
                qs[n_here] = q
                ps[n_here] = p
                n_here += 1
                p_lo = min(p_lo, p)
                p_hi = max(p_hi, p)
            p = p_lo
            while n_here > 0:  # one particle at a time, the lowest index first, q ascending
                first = FIRST
                nxt = np.int64(1 << 62)
                for u in range(n_here):
                    if ps[u] == p:
                        if m < cap:
                            link_x[m] = x
                            link_q[m] = qs[u] | first
                        first = 0
                        m += 1
                    elif ps[u] > p:
                        nxt = min(nxt, ps[u])
                if p == p_hi:
                    break
                p = nxt
        elif pid[x] >= 0:
            for q in range(1, 19):
                z = x + off[q]
                g = flag[z]
                if _liquid(g, fs) or (g == PARTICLE and pid[z] == pid[x]):
                    continue
                if nm < mcap:
                    miss_y[nm] = x
                    miss_q[nm] = q
                nm += 1
    return m, nm


@numba.njit(cache=True)
def merge_links(old_x, old_q, n_old, new_x, new_q, n_new, touched, n_touched, out_x, out_q):
    """The links [0, n_old) of old_x, old_q without those of the fluid cells touched[:n_touched]
    (ascending; touch_cells), merged with the new links [0, n_new) of those cells (add_links
    on them in that order), into out_x, out_q (capacity n_old + n_new), ordered by fluid cell:
    the order in which fill_and_force reads the populations of each direction from low to
    high addresses (6% faster than the order in which the surface cells reach the fluid
    cells, 30% suspension), and the same order as a build of all links. The old links
    between touched cells are copied as blocks. Returns the number of links."""
    a = 0  # next old link to copy
    b = 0  # next new link
    w = 0
    for s in range(n_touched):
        x = touched[s]
        lo = a + np.searchsorted(old_x[a:n_old], x)  # the old links of x: [lo, hi)
        hi = lo
        while hi < n_old and old_x[hi] == x:
            hi += 1
        if lo > a:
            out_x[w:w + lo - a] = old_x[a:lo]
            out_q[w:w + lo - a] = old_q[a:lo]
            w += lo - a
        a = hi
        while b < n_new and new_x[b] == x:
            out_x[w] = x
            out_q[w] = new_q[b]
            b += 1
            w += 1
    if n_old > a:
        out_x[w:w + n_old - a] = old_x[a:n_old]
        out_q[w:w + n_old - a] = old_q[a:n_old]
        w += n_old - a
    return w


@numba.njit(cache=True)
def missing_faces(miss_y, miss_q, n_miss, shape, lo, period, px, pid, acc):
    """Add to acc (n, 2 NC; _acc_add) the sums over the missing faces (y, q) of add_links of
    w_q c_q (components 6-8) and r_y x w_q c_q (9-11), r_y the lever arm of cell y's centre.
    Over a particle's closed surface the faces' w_q c_q sum to zero, so these are the sums
    over its links of w_q c_qb and of w_q r x c_qb (r the link midpoint's lever arm
    r_y + c_q / 2; c_q x c_qb = 0), exactly zero for a particle surrounded by liquid
    (Coupling.corrected). The faces of one cell (consecutive, q ascending: add_links) are
    summed in floating point and rounded once: a cell is on one rank, so the sums do not
    depend on the decomposition."""
    nx, ny = shape[0], shape[1]
    inv = _inverse(period)
    l = 0
    while l < n_miss:
        y = miss_y[l]
        p = pid[y]
        rx, ry, rz = _lever(y, nx, nx * ny, lo, period, inv, px, p)
        sx = sy = sz = 0.0
        while l < n_miss and miss_y[l] == y:
            q = np.int64(miss_q[l])
            w = _W[q]
            sx += w * _C[q, 0]
            sy += w * _C[q, 1]
            sz += w * _C[q, 2]
            l += 1
        _acc_force(acc, p, sx, sy, sz, rx, ry, rz, 6)


@numba.njit(inline="always")
def link_geometry(q, x, shape, tcell, cell_r, pid, pv, pw):
    """(p, rx, ry, rz, ux, uy, uz) of the link (x, q): its particle p = pid[y] (y = x - c_q),
    the lever arm r = x_b - X = r_y + c_q / 2 of the link midpoint x_b (half-way between the
    centres of the particle cell y and the fluid cell x; r_y = cell_r[tcell[y]], map_cells)
    and the particle's velocity u_b = v + omega x r there."""
    nx, ny = shape[0], shape[1]
    y = x - (_C[q, 0] + _C[q, 1] * nx + _C[q, 2] * nx * ny)
    p = pid[y]
    t = tcell[y]
    rx = cell_r[t, 0] + 0.5 * _C[q, 0]
    ry = cell_r[t, 1] + 0.5 * _C[q, 1]
    rz = cell_r[t, 2] + 0.5 * _C[q, 2]
    ux = pv[p, 0] + pw[p, 1] * rz - pw[p, 2] * ry
    uy = pv[p, 1] + pw[p, 2] * rx - pw[p, 0] * rz
    uz = pv[p, 2] + pw[p, 0] * ry - pw[p, 1] * rx
    return p, rx, ry, rz, ux, uy, uz


@numba.njit(cache=True)
def fill_moving_links(F, base, G, shape, link_x, link_q, n_links, tcell, cell_r, pid, pv, pw, rho_w):
    """Moving bounce-back (Ladd 1994): the particle slot (q, x - c_q) of copy `base` gets

        f_q(x, t + 1) = f*_qb(x, t) + 6 w_q rho_w (c_q . u_b)

    (= f*_qb - 2 w_qb rho_w (c_qb . u_b) / c_s^2, qb = opposite of q), with u_b = v + omega x
    (x_b - X) the particle's velocity at the link midpoint x_b (link_geometry). Reads F (the
    fluid cells' f*). Writes the slots. Each slot belongs to one link: the order does not
    matter. fill_and_force does this and the force in one pass."""
    nx, ny = shape[0], shape[1]
    sy = nx
    sz = nx * ny
    for l in range(n_links):
        x = link_x[l]
        q = np.int64(link_q[l]) & QMASK
        p, rx, ry, rz, ux, uy, uz = link_geometry(q, x, shape, tcell, cell_r, pid, pv, pw)
        cu = _C[q, 0] * ux + _C[q, 1] * uy + _C[q, 2] * uz
        F[base + q * G + x - (_C[q, 0] + _C[q, 1] * sy + _C[q, 2] * sz)] = F[base + _OPP[q] * G + x] + \
            6.0 * _W[q] * rho_w * cu


@numba.njit(cache=True)
def link_forces(F, base, G, shape, link_x, link_q, n_links, tcell, cell_r, pid, pv, pw, galilean,
                force, torque):
    """Momentum exchange on the moving links, per particle: force (n, 3) and torque (n, 3),
    zeroed first, then accumulated in link order (deterministic on one rank).

    With f_in = f*_qb(x) (leaving fluid cell x into the particle along c_qb) and f_out = the
    slot value f_q(x, t + 1) (coming back along c_q = -c_qb), each link gives (Wen et al.
    2014, Galilean invariant, `galilean` true):

        dF = f_in (c_qb - u_b) - f_out (c_q - u_b) = (f_in + f_out) c_qb - (f_in - f_out) u_b

    or, `galilean` false, the plain momentum exchange (f_in + f_out) c_qb (Ladd 1994). Torque
    dT = (x_b - X) x dF (link_geometry). The force is the one the fluid exerts on the
    particle in one time step (lattice units). Reads F copy `base` after the fill."""
    nx, ny = shape[0], shape[1]
    sy = nx
    sz = nx * ny
    force[:] = 0.0
    torque[:] = 0.0
    for l in range(n_links):
        x = link_x[l]
        q = np.int64(link_q[l]) & QMASK
        p, rx, ry, rz, ux, uy, uz = link_geometry(q, x, shape, tcell, cell_r, pid, pv, pw)
        fin = F[base + _OPP[q] * G + x]
        fout = F[base + q * G + x - (_C[q, 0] + _C[q, 1] * sy + _C[q, 2] * sz)]
        _add_link(p, q, fin, fout, rx, ry, rz, ux, uy, uz, galilean, force, torque)


@numba.njit(inline="always")
def _link_force(q, fin, fout, ux, uy, uz, galilean, rho_ref):
    """The momentum exchange of one link (link_forces), relative to the pressure rho_ref / 3
    (0: the absolute one)."""
    qb = _OPP[q]
    s = fin + fout - 2.0 * _W[q] * rho_ref
    fx = s * _C[qb, 0]
    fy = s * _C[qb, 1]
    fz = s * _C[qb, 2]
    if galilean:
        d = fin - fout
        fx -= d * ux
        fy -= d * uy
        fz -= d * uz
    return fx, fy, fz


@numba.njit(inline="always")
def _add_link(p, q, fin, fout, rx, ry, rz, ux, uy, uz, galilean, force, torque):
    fx, fy, fz = _link_force(q, fin, fout, ux, uy, uz, galilean, 0.0)
    _add_force_torque(force, torque, p, fx, fy, fz, rx, ry, rz)


@numba.njit(inline="always")
def _add_force_torque(force, torque, p, fx, fy, fz, rx, ry, rz):
    """force[p] += f and torque[p] += r x f."""
    force[p, 0] += fx
    force[p, 1] += fy
    force[p, 2] += fz
    torque[p, 0] += ry * fz - rz * fy
    torque[p, 1] += rz * fx - rx * fz
    torque[p, 2] += rx * fy - ry * fx


# Per-particle sums in fixed point: each term rounded to a multiple of 2^-54 (lattice units; a
# term must stay below 2^(63 - 54) = 512: a link's force is below 1, its torque below 1 times
# the lever arm in cells). With 2^-50 the rounding of a co-moving sphere's links repeated
# itself step after step: 4.8e-12 of the Stokes scale over 120 steps (test_galilean_invariance).
FORCE_EXP = 54


NC = 14  # fixed-point components per particle (see fill_and_force)
_WQ = np.rint(W * 2.0 ** 54).astype(np.int64)  # w_q in units of 2^-FORCE_EXP (FORCE_EXP = 54)
WH = _WQ >> 26
WL = _WQ - (WH << 26)


@numba.njit(inline="always")
def _acc_add(acc, p, k, v):
    """Add v to the fixed-point sum k of particle p (components: fill_and_force): acc[p, k]
    takes the high part (units of 2^(26 - FORCE_EXP)) and acc[p, NC + k] the low part (units
    of 2^-FORCE_EXP, 0 <= low < 2^26) of v rounded to 2^-FORCE_EXP. Integer sums are exact in
    any order: a particle's sum over the links of all ranks does not depend on the
    decomposition (Coupling.forces_fixed, Migrator.return_sums)."""
    h, low = _q(v)
    acc[p, k] += h
    acc[p, NC + k] += low


@numba.njit(inline="always")
def _acc_force(acc, p, fx, fy, fz, rx, ry, rz, k0=0):
    """Add the vector f to the fixed-point sums k0..k0+2 of particle p and its moment r x f
    to k0+3..k0+5 (_acc_add)."""
    _acc_add(acc, p, k0, fx)
    _acc_add(acc, p, k0 + 1, fy)
    _acc_add(acc, p, k0 + 2, fz)
    _acc_add(acc, p, k0 + 3, ry * fz - rz * fy)
    _acc_add(acc, p, k0 + 4, rz * fx - rx * fz)
    _acc_add(acc, p, k0 + 5, rx * fy - ry * fx)


PREFETCH = 16
MASS_EXP = 50  # the links' mass is also summed in fixed point, multiples of 2^-50 (as kernels.boundary.INFLOW_EXP)


@numba.njit(inline="always")
def _q(v):
    """(high, low) parts of v rounded to a multiple of 2^-FORCE_EXP (see _acc_add)."""
    iv = np.int64(np.rint(v * 18014398509481984.0))  # 2^FORCE_EXP
    h = iv >> 26
    return h, iv - (h << 26)


@numba.njit(inline="always")
def _group_add(acc, p, fx, fy, fz, tx, ty, tz, s12, wh, wl):
    """Add one fluid cell's links to particle p's fixed-point sums (fill_and_force)."""
    _acc_add(acc, p, 0, fx)
    _acc_add(acc, p, 1, fy)
    _acc_add(acc, p, 2, fz)
    _acc_add(acc, p, 3, tx)
    _acc_add(acc, p, 4, ty)
    _acc_add(acc, p, 5, tz)
    _acc_add(acc, p, 12, s12)
    acc[p, 13] += wh  # w_q, rounded like _q, from tables
    acc[p, NC + 13] += wl


@numba.njit(cache=True, inline="always", fastmath={"contract"})
def _fill_span(F, base, G, shape, link_x, link_q, l0, l1, tcell, cell_r, pid, pv, pw, rho_w, galilean,
               acc, fs, flag, rho_gas, fs_mass, fs_phi, out):
    """fill_and_force on the links l0..l1 - 1 (whole fluid cells): acc (n, 2 NC) gets their
    sums (added), out (4,) the fixed-point mass sums (hi, mlo, phi_, plo)."""
    nx, ny = shape[0], shape[1]
    sy = nx
    sz = nx * ny
    hi = np.int64(0)
    mlo = np.int64(0)
    phi_ = np.int64(0)
    plo = np.int64(0)
    scale = 2.0 ** MASS_EXP
    rho_ref = rho_gas if fs else 0.0
    gx = np.int64(-1)  # the group (fluid cell, particle) being summed (gp -1: none), its flag and sums
    gp = np.int64(-1)
    gf = FLUID
    sfx = sfy = sfz = stx = sty = stz = s12 = sd = 0.0
    wh = np.int64(0)
    wl = np.int64(0)
    Rx = Ry = Rz = Ux = Uy = Uz = wx = wy = wz = 0.0
    # per direction: where a link's two populations are (relative to its fluid cell), as
    # unsigned offsets (no negative-index checks), and the wall term
    src = np.empty(19, np.uint64)
    dst = np.empty(19, np.uint64)
    w6 = np.empty(19)
    w2r = np.empty(19)  # the reference pressure's part of a link (_link_force)
    cf = np.empty((19, 3))  # c_q as floats (no conversion per link)
    for k in range(19):
        src[k] = np.uint64(base + _OPP[k] * G)
        dst[k] = np.uint64(base + k * G - (_C[k, 0] + _C[k, 1] * sy + _C[k, 2] * sz))
        w6[k] = 6.0 * _W[k] * rho_w
        w2r[k] = 2.0 * _W[k] * rho_ref
        for a in range(3):
            cf[k, a] = _C[k, a]
    for l in range(l0, l1 + 1):
        first = True
        q = np.int64(0)
        if l < l1:
            if l + PREFETCH < l1:
                xa = link_x[l + PREFETCH]
                qa = np.int64(link_q[l + PREFETCH]) & QMASK
                prefetch_read(F, src[qa] + np.uint64(xa))
                prefetch_write(F, dst[qa] + np.uint64(xa))
            qq = np.int64(link_q[l])
            q = qq & QMASK
            first = qq != q
        if first:
            if gp >= 0:  # the last group is complete: round its sums once
                _group_add(acc, gp, sfx, sfy, sfz, stx, sty, stz, s12, wh, wl)
                if gf == INTERFACE:
                    fs_mass[gx] += sd
                v = np.int64(np.rint(sd * scale))
                h = v >> 26
                hi += h
                mlo += v - (h << 26)
                if gf == FLUID:
                    phi_ += h
                    plo += v - (h << 26)
                gp = -1
            if l == l1:
                break
            x = link_x[l]
            fx_ = flag[x] if fs else FLUID
            if fx_ == GAS:
                continue  # its links too (gp stays -1)
            # the group's particle (that of the particle cell y = x - c_q), the lever arm R of
            # the fluid cell's centre (that of y + c_q) and the particle's velocity there
            y = x - (_C[q, 0] + _C[q, 1] * sy + _C[q, 2] * sz)
            t0 = tcell[y]
            gx, gp, gf = x, np.int64(pid[y]), fx_
            Rx = cell_r[t0, 0] + _C[q, 0]
            Ry = cell_r[t0, 1] + _C[q, 1]
            Rz = cell_r[t0, 2] + _C[q, 2]
            wx, wy, wz = pw[gp, 0], pw[gp, 1], pw[gp, 2]
            Ux = pv[gp, 0] + wy * Rz - wz * Ry
            Uy = pv[gp, 1] + wz * Rx - wx * Rz
            Uz = pv[gp, 2] + wx * Ry - wy * Rx
            sfx = sfy = sfz = stx = sty = stz = s12 = sd = 0.0
            wh = np.int64(0)
            wl = np.int64(0)
        elif gp < 0:
            continue
        # the link midpoint: r = R - c_q / 2, u_b = v + omega x r = U - omega x c_q / 2
        cx = cf[q, 0]
        cy = cf[q, 1]
        cz = cf[q, 2]
        hx = 0.5 * cx
        hy = 0.5 * cy
        hz = 0.5 * cz
        rx = Rx - hx
        ry = Ry - hy
        rz = Rz - hz
        ux = Ux - (wy * hz - wz * hy)
        uy = Uy - (wz * hx - wx * hz)
        uz = Uz - (wx * hy - wy * hx)
        cu = cx * ux + cy * uy + cz * uz
        xu = np.uint64(gx)
        fin = F[src[q] + xu]
        fout = fin + w6[q] * cu
        F[dst[q] + xu] = fout
        d = fout - fin  # exact (Sterbenz): the mass this link moves
        if gf == INTERFACE:
            d = d * fs_phi[gx]
        sd += d
        # _link_force with c_qb = -c_q
        sl = fin + fout - w2r[q]
        fx = -(sl * cx)
        fy = -(sl * cy)
        fz = -(sl * cz)
        if galilean:
            dl = fin - fout
            fx -= dl * ux
            fy -= dl * uy
            fz -= dl * uz
        sfx += fx
        sfy += fy
        sfz += fz
        stx += ry * fz - rz * fy
        sty += rz * fx - rx * fz
        stz += rx * fy - ry * fx
        s12 += 0.5 * (fin + fout)
        wh += WH[q]
        wl += WL[q]
    out[0] = hi
    out[1] = mlo
    out[2] = phi_
    out[3] = plo


@numba.njit(cache=True, parallel=True, fastmath={"contract"})
def fill_and_force(F, base, G, shape, link_x, link_q, n_links, tcell, cell_r, pid, pv, pw, rho_w, galilean,
                   force, torque, acc, acc_t, fs, flag, rho_gas, fs_mass, fs_phi):
    """fill_moving_links and link_forces in one pass over the links (one visit of each link's
    two populations instead of two). The two cache lines of the link PREFETCH ahead are
    asked for (kernels.prefetch). A link (x, q) of add_links; its particle cell y = x - c_q,
    its lever arm from cell_r[tcell[y]] (map_cells).

    acc (n, 2 NC) int64, zeroed first (acc_t (T, n, 2 NC): scratch, one per span; T spans):
    per particle, in fixed point (_acc_add), the sums over its links of
      0-2   the momentum exchange dF (link_forces),
      3-5   its torque r x dF,
      12    (f_in + f_out) / 2,
      13    w_q,
    (6-11, w_q c_qb and w_q r x c_qb, come from the missing faces: missing_faces). The links
    of one fluid cell and one particle (a group, add_links) are summed in floating point in
    q order, and each sum is rounded to fixed point once: integer sums are exact in any
    order and a fluid cell is on one rank, so the sums have the same bits on any
    decomposition. The group's particle, the lever arm R of its fluid cell and the
    particle's velocity there are read once; a link's midpoint is R - c_q / 2. Over a
    particle's whole surface the sums 6-11 are zero (a discrete closed surface); where it
    touches a wall or another particle they are not, and dF carries the absolute pressure
    rho / 3 on the other faces only (Coupling.corrected). force and torque (n, 3) get the
    sums 0-5.

    With a free surface (`fs`): the links of cells that are gas now are skipped (no slot, no
    force, no mass); dF is relative to the gas pressure rho_gas / 3 (as the walls' forces,
    kernels.boundary.link_forces: the dry side has no links to balance the absolute pressure);
    the mass a group moves into an interface cell, each link's weighted by the cell's fill
    fs_phi[x] (a film against the particle, as the free surface weights an
    interface-interface link), is added to its tracked mass fs_mass[x] now (a fluid cell's
    mass is its populations': it gets its links' mass when it next streams).

    Returns (dm, hi, mlo, phi_, plo): (hi, mlo) the mass the next streaming moves from the
    particles into the fluid through the links (the sum of slot value - f*_qb(x)) as a
    fixed-point integer hi 2^26 + mlo in units of 2^-MASS_EXP, each group's sum rounded; dm
    the same as a float; (phi_, plo) that of the links of fluid cells (pending until the
    next streaming). Integer sums: the same on any number of threads.

    Compiled with floating-point contraction (fused multiply-adds, decided once for the one
    loop every span runs: the same bits on any rank and thread count; 10% faster on the
    2-core VM, 30% suspension)."""
    T = acc_t.shape[0]
    bounds = np.empty(T + 1, np.int64)  # spans of whole fluid cells
    bounds[0] = 0
    bounds[T] = n_links
    for c in range(1, T):
        l = max(c * n_links // T, bounds[c - 1])
        while l < n_links and (link_q[l] < FIRST or (l > 0 and link_x[l] == link_x[l - 1])):
            l += 1
        bounds[c] = l
    out = np.zeros((T, 4), np.int64)
    for c in numba.prange(T):
        acc_t[c] = 0
        if bounds[c + 1] > bounds[c]:
            _fill_span(F, base, G, shape, link_x, link_q, bounds[c], bounds[c + 1], tcell, cell_r, pid, pv,
                       pw, rho_w, galilean, acc_t[c], fs, flag, rho_gas, fs_mass, fs_phi, out[c])
    acc[:] = 0
    for c in range(T):
        for p in range(acc.shape[0]):
            for k in range(2 * NC):
                acc[p, k] += acc_t[c, p, k]
    hi = np.int64(0)
    mlo = np.int64(0)
    phi_ = np.int64(0)
    plo = np.int64(0)
    for c in range(T):
        hi += out[c, 0]
        mlo += out[c, 1]
        phi_ += out[c, 2]
        plo += out[c, 3]
    hs = 2.0 ** (26 - FORCE_EXP)
    ls = 2.0 ** -FORCE_EXP
    for p in range(force.shape[0]):
        for k in range(3):
            force[p, k] = acc[p, k] * hs + acc[p, NC + k] * ls
            torque[p, k] = acc[p, 3 + k] * hs + acc[p, NC + 3 + k] * ls
    dm = hi * 2.0 ** (26 - MASS_EXP) + mlo * 2.0 ** -MASS_EXP
    return dm, hi, mlo, phi_, plo


@numba.njit(cache=True)
def covered_transfer(F, base, G, shape, lo, period, cells, cell_p, n, px, mass, impulse, impulse_torque, acc,
                     fs, cov_f, fs_mass, phi):
    """Cells just covered by a particle give it their fluid: mass[t] = sum_q f*_q of cell
    cells[t] (the fluid mass it leaves, for the mass book), and its momentum sum_q f*_q c_q is
    added to impulse[cell_p[t]] (and (x - X) x that to impulse_torque). Interior cells only
    (a ghost cell is its owner's: mass 0, no momentum). Reads F copy `base` before the slots
    of the new links are filled. impulse and impulse_torque are not zeroed here; nor is acc
    (n, 2 NC), which gets the same terms in fixed point (_acc_add, components 0-5).

    With a free surface (`fs`; cov_f the flags the cells had, map_cells): an interface cell
    gives its tracked mass fs_mass[x] and that fraction m / rho of its momentum, a gas cell
    nothing; every covered cell, ghosts too, ends with fs_mass = phi = 0."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    for t in range(n):
        x = cells[t]
        i, j, k = _cell_ijk(x, nx, ny)
        interior = not (i < 1 or i > nx - 2 or j < 1 or j > ny - 2 or k < 1 or k > nz - 2)
        f = cov_f[t]
        held = 0.0
        if fs:
            held = fs_mass[x]
            fs_mass[x] = 0.0
            phi[x] = 0.0
        if not interior or (fs and f == GAS):
            mass[t] = 0.0
            continue
        rho, jx, jy, jz = cell_moments(F, base, G, x)
        mass[t] = rho
        if fs and f == INTERFACE:
            s = held / rho
            mass[t] = held
            jx *= s
            jy *= s
            jz *= s
        p = cell_p[t]
        rx = _nearest(lo[0] + i + 0.5 - px[p, 0], period[0])
        ry = _nearest(lo[1] + j + 0.5 - px[p, 1], period[1])
        rz = _nearest(lo[2] + k + 0.5 - px[p, 2], period[2])
        _add_force_torque(impulse, impulse_torque, p, jx, jy, jz, rx, ry, rz)
        _acc_force(acc, p, jx, jy, jz, rx, ry, rz)


@numba.njit(inline="always")
def _neighbour(x, i, j, k, q, nx, ny, nz, edge):
    """Flat index of the neighbour of cell x (local i, j, k) along c_q, or -1 when it lies
    outside the ghosted block (edge 0) or outside the interior (edge 1)."""
    ii = i + _C[q, 0]
    jj = j + _C[q, 1]
    kk = k + _C[q, 2]
    if ii < edge or ii > nx - 1 - edge or jj < edge or jj > ny - 1 - edge or kk < edge or kk > nz - 1 - edge:
        return -1
    return x + _C[q, 0] + _C[q, 1] * nx + _C[q, 2] * nx * ny


@numba.njit(cache=True)
def wrap_images(F, base, G, shape, wrap, cells, n):
    """The periodic images within the block of the cells just refilled (cells[:n], the
    uncovered ones; ghosts skipped), in copy `base`, on the axes a where wrap[a] is 1 (the
    stream-collide kernels write the other cells' images: codegen.wrap_lines, with the same
    rule): a cell on the last interior layer of such an axis writes its populations moving
    out through that side into the ghost layer on the other side, the first layer those
    moving out through the low side, and a cell on two such sides the edge image too."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    st = np.array([1, nx, nx * ny], np.int64)
    lo = np.zeros(3, np.bool_)
    hi = np.zeros(3, np.bool_)
    for t in range(n):
        x = cells[t]
        i, j, k = _cell_ijk(x, nx, ny)
        if i < 1 or i > nx - 2 or j < 1 or j > ny - 2 or k < 1 or k > nz - 2:
            continue
        pos = (i, j, k)
        on = False
        for a in range(3):
            lo[a] = wrap[a] == 1 and pos[a] == 1
            hi[a] = wrap[a] == 1 and pos[a] == shape[a] - 2
            on = on or lo[a] or hi[a]
        if not on:
            continue
        for q in range(1, 19):
            a0 = -1
            a1 = -1
            for a in range(3):
                if _C[q, a] != 0:
                    if a0 < 0:
                        a0 = a
                    else:
                        a1 = a
            s0 = hi[a0] if _C[q, a0] > 0 else lo[a0]
            s1 = a1 >= 0 and (hi[a1] if _C[q, a1] > 0 else lo[a1])
            o0 = _C[q, a0] * (shape[a0] - 2) * st[a0]
            o1 = _C[q, a1] * (shape[a1] - 2) * st[a1] if a1 >= 0 else 0
            src = base + q * G + x
            if s0:
                F[src - o0] = F[src]
            if s1:
                F[src - o1] = F[src]
            if s0 and s1:
                F[src - o0 - o1] = F[src]


@numba.njit(cache=True)
def classify_uncovered(shape, cells, n, flag, stamp, epoch, phi):
    """With a free surface: the kind of each cell a particle just uncovered (cells[:n], flag
    FLUID from map_cells, stamp -epoch), from the flags of its 18 neighbours before this map
    (the neighbours uncovered now count apart):
      no FLUID or INTERFACE neighbour: GAS (the particle left the liquid: it brings none);
      a GAS or an uncovered neighbour: INTERFACE, with phi the mean fill of its FLUID (1),
        INTERFACE (phi) and GAS (0) neighbours (refill gives it that fraction of its cell);
      otherwise FLUID.
    So a fluid cell never touches gas. Ghost cells are classified from the neighbours the
    block has; the caller then exchanges flags and fill (the owners' values)."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    for t in range(n):
        x = cells[t]
        i, j, k = _cell_ijk(x, nx, ny)
        liquid = 0
        gas = 0
        unc = 0
        fsum = 0.0
        cnt = 0
        for q in range(1, 19):
            y = _neighbour(x, i, j, k, q, nx, ny, nz, 0)
            if y < 0:
                continue
            if stamp[y] == -epoch:
                unc += 1
                continue
            fy = flag[y]
            if fy == FLUID:
                liquid += 1
                fsum += 1.0
                cnt += 1
            elif fy == INTERFACE:
                liquid += 1
                fsum += phi[y]
                cnt += 1
            elif fy == GAS:
                gas += 1
                cnt += 1
        if liquid == 0:
            flag[x] = GAS
            phi[x] = 0.0
        elif gas > 0 or unc > 0:
            flag[x] = INTERFACE
            phi[x] = fsum / cnt
        else:
            flag[x] = FLUID
            phi[x] = 1.0


@numba.njit(inline="always")
def _usable(flag, stamp, epoch, n):
    """Neighbour n was liquid (fluid or interface) before this map and still is (not
    covered, not just uncovered)."""
    return (flag[n] == FLUID or flag[n] == INTERFACE) and stamp[n] != -epoch


@numba.njit(cache=True)
def neighbour_density(F, base, G, shape, cells, n, flag, stamp, epoch, rho_field):
    """For each uncovered cell cells[t] (interior or ghost), rho_field[y] = sum_q f*_q(y) for
    each of its neighbours y that is an interior cell and usable (fluid before and after
    this map). The caller then exchanges rho_field's ghosts, so that refill reads the same
    neighbour densities on any decomposition (a ghost's populations are only those that
    stream into the block). Reads F copy `base`."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    for t in range(n):
        x = cells[t]
        i, j, k = _cell_ijk(x, nx, ny)
        for q in range(1, 19):
            y = _neighbour(x, i, j, k, q, nx, ny, nz, 1)
            if y < 0 or not _usable(flag, stamp, epoch, y):
                continue
            rho_field[y] = cell_density(F, base, G, y)


REFILL_EQUILIBRIUM = 0
REFILL_NEQ = 1


@numba.njit(cache=True)
def refill(F, base, G, shape, lo, period, cells, cell_p, n, flag, stamp, epoch, rho_field, px, pv, pw, mode,
           mass, impulse, impulse_torque, acc, fs, fs_mass, phi):
    """Populations of the cells a particle just uncovered (interior ones; a ghost gets its
    owner's values from the next halo exchange), in copy `base`:

      mode REFILL_EQUILIBRIUM: f_q = f_eq_q(rho, u_b), with rho the mean density (rho_field,
        see neighbour_density) of the usable neighbours, 1 without any, and u_b = v + omega x
        (x - X) the surface velocity of the particle that left the cell, at its centre;
      mode REFILL_NEQ: the same plus the non-equilibrium part f*_q - f_eq_q(rho_n, u_n) of the
        interior usable neighbour n most aligned with the outward normal (x - X) (lowest q on a
        tie; none: equilibrium only). Taken from the post-collision populations of n, as the
        refilled cell's are post-collision ones (Guo, Zheng & Shi's non-equilibrium
        extrapolation). Only interior neighbours hold all 19 populations, so at a block face
        this can choose differently on another decomposition.

    mass[t] = sum_q f_q (the fluid mass the cell brings, for the mass book; 0 for a ghost).
    cell_p[t] < 0 (the particle that left the cell is no longer listed): u_b = 0, no impulse.
    The momentum sum_q f_q c_q is taken from impulse[cell_p[t]] (and its moment from
    impulse_torque; and in fixed point from acc, see _acc_add). Reads flag, stamp (uncovered
    cells: -epoch), rho_field (exchanged).

    With a free surface (`fs`, after classify_uncovered): a cell that is gas now gets nothing
    (mass 0, no impulse); an interface cell holds the fraction phi[x] of its populations'
    mass and momentum (fs_mass[x] = mass[t] = phi sum_q f_q); a fluid cell fs_mass = rho."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    sy = nx
    sz = nx * ny
    for t in range(n):
        x = cells[t]
        i, j, k = _cell_ijk(x, nx, ny)
        if i < 1 or i > nx - 2 or j < 1 or j > ny - 2 or k < 1 or k > nz - 2 or (fs and flag[x] == GAS):
            mass[t] = 0.0
            continue
        p = cell_p[t]
        rx = ry = rz = ux = uy = uz = 0.0
        if p >= 0:
            rx, ry, rz, ux, uy, uz = _surface_velocity(p, lo[0] + i + 0.5, lo[1] + j + 0.5, lo[2] + k + 0.5,
                                                       px, pv, pw, period)
        rsum = 0.0
        cnt = 0
        best = -1
        best_dot = -1e300
        for q in range(1, 19):
            ii = i + _C[q, 0]
            jj = j + _C[q, 1]
            kk = k + _C[q, 2]
            if ii < 0 or ii > nx - 1 or jj < 0 or jj > ny - 1 or kk < 0 or kk > nz - 1:
                continue
            y = x + _C[q, 0] + _C[q, 1] * sy + _C[q, 2] * sz
            if not _usable(flag, stamp, epoch, y):
                continue
            rsum += rho_field[y]
            cnt += 1
            if ii >= 1 and ii <= nx - 2 and jj >= 1 and jj <= ny - 2 and kk >= 1 and kk <= nz - 2:
                dot = (_C[q, 0] * rx + _C[q, 1] * ry + _C[q, 2] * rz) / math.sqrt(
                    _C[q, 0] * _C[q, 0] + _C[q, 1] * _C[q, 1] + _C[q, 2] * _C[q, 2])
                if dot > best_dot:
                    best_dot = dot
                    best = y
        rho = rsum / cnt if cnt > 0 else 1.0
        usq = 1.5 * (ux * ux + uy * uy + uz * uz)
        nrho = 0.0
        nux = nuy = nuz = nusq = 0.0
        use_neq = mode == REFILL_NEQ and best >= 0
        if use_neq:
            nrho, jx, jy, jz = cell_moments(F, base, G, best)
            nux = jx / nrho
            nuy = jy / nrho
            nuz = jz / nrho
            nusq = 1.5 * (nux * nux + nuy * nuy + nuz * nuz)
        m = 0.0
        mx = 0.0
        my = 0.0
        mz = 0.0
        for a in range(19):
            cu = _C[a, 0] * ux + _C[a, 1] * uy + _C[a, 2] * uz
            f = _W[a] * rho * (1.0 + 3.0 * cu + 4.5 * cu * cu - usq)
            if use_neq:
                cn = _C[a, 0] * nux + _C[a, 1] * nuy + _C[a, 2] * nuz
                f += F[base + a * G + best] - _W[a] * nrho * (1.0 + 3.0 * cn + 4.5 * cn * cn - nusq)
            F[base + a * G + x] = f
            m += f
            mx += f * _C[a, 0]
            my += f * _C[a, 1]
            mz += f * _C[a, 2]
        if fs:
            s = phi[x]
            if flag[x] == INTERFACE:
                m *= s
                mx *= s
                my *= s
                mz *= s
            fs_mass[x] = m
        mass[t] = m
        if p < 0:
            continue
        impulse[p, 0] -= mx
        impulse[p, 1] -= my
        impulse[p, 2] -= mz
        impulse_torque[p, 0] -= ry * mz - rz * my
        impulse_torque[p, 1] -= rz * mx - rx * mz
        impulse_torque[p, 2] -= rx * my - ry * mx
        _acc_force(acc, p, -mx, -my, -mz, rx, ry, rz)


@numba.njit(cache=True)
def lubrication_pairs(cx, cr, cpar, cv, px, period, mu, h_c, h_min, force, torque, pm, cap):
    """Normal lubrication correction between component spheres a, b of different particles
    whose gap h = |x_b - x_a| - r_a - r_b is below h_c (Nguyen & Ladd 2002; REFERENCES.md):

        F_a = -6 pi mu (r_a r_b / (r_a + r_b))^2 (1/h' - 1/h_c) ((v_a - v_b) . n) n,  F_b = -F_a

    with n the unit vector from a to b, v the component velocities (rigid-body velocity of the
    parent at the component centre), h' = max(h, h_min) (the cut-off against the 1/h
    singularity; contacts, h < 0, take h_min too). The lattice resolves the lubrication
    force down to gaps of about one cell; the correction adds the part it misses below h_c.
    Accumulated (not zeroed) into force/torque of the parents cpar (torque about the parent
    centre px). All pairs: O(m^2), for the few components of one block's neighbourhood.

    cap > 0: the coefficient (the force per unit approach speed) is at most cap m*, m* =
    pm_a pm_b / (pm_a + pm_b) the reduced mass of the parents (pm: the particles' masses,
    lattice units). The force is held over a time step: as an explicit damper it overshoots
    beyond 1 m* per step and is unstable beyond 2 (touching grains, at h_min, would have
    thousands)."""
    m = cx.shape[0]
    for a in range(m):
        for b in range(a + 1, m):
            pa = cpar[a]
            pb = cpar[b]
            if pa == pb:
                continue
            dx = _nearest(cx[b, 0] - cx[a, 0], period[0])
            dy = _nearest(cx[b, 1] - cx[a, 1], period[1])
            dz = _nearest(cx[b, 2] - cx[a, 2], period[2])
            dist = math.sqrt(dx * dx + dy * dy + dz * dz)
            h = dist - cr[a] - cr[b]
            if h >= h_c or dist == 0.0:
                continue
            he = max(h, h_min)
            nx = dx / dist
            ny = dy / dist
            nz = dz / dist
            vn = (cv[a, 0] - cv[b, 0]) * nx + (cv[a, 1] - cv[b, 1]) * ny + (cv[a, 2] - cv[b, 2]) * nz
            rr = cr[a] * cr[b] / (cr[a] + cr[b])
            coef = 6.0 * math.pi * mu * rr * rr * (1.0 / he - 1.0 / h_c)
            if cap > 0.0:
                coef = min(coef, cap * pm[pa] * pm[pb] / (pm[pa] + pm[pb]))
            s = -coef * vn
            fx = s * nx
            fy = s * ny
            fz = s * nz
            _add_force(pa, fx, fy, fz, cx[a], px, period, force, torque)
            _add_force(pb, -fx, -fy, -fz, cx[b], px, period, force, torque)


@numba.njit(inline="always")
def _add_force(p, fx, fy, fz, at, px, period, force, torque):
    rx = _nearest(at[0] - px[p, 0], period[0])
    ry = _nearest(at[1] - px[p, 1], period[1])
    rz = _nearest(at[2] - px[p, 2], period[2])
    _add_force_torque(force, torque, p, fx, fy, fz, rx, ry, rz)


@numba.njit(cache=True)
def lubrication_walls(cx, cr, cpar, cv, px, period, wall_n, wall_d, mu, h_c, h_min, force, torque, pm, cap):
    """Normal lubrication correction between component spheres and plane walls n . x = d
    (wall_n (k, 3) unit normals pointing into the fluid, wall_d (k,)): gap h = n . x_a - d - r_a,
    and for h < h_c

        F_a = -6 pi mu r_a^2 (1/h' - 1/h_c) (v_a . n) n,   h' = max(h, h_min)

    (the pair formula with r_b -> infinity). Accumulated into force/torque of the parents.
    cap > 0: the coefficient is at most cap pm (see lubrication_pairs)."""
    for a in range(cx.shape[0]):
        for w in range(wall_n.shape[0]):
            nx = wall_n[w, 0]
            ny = wall_n[w, 1]
            nz = wall_n[w, 2]
            h = nx * cx[a, 0] + ny * cx[a, 1] + nz * cx[a, 2] - wall_d[w] - cr[a]
            if h >= h_c:
                continue
            he = max(h, h_min)
            vn = cv[a, 0] * nx + cv[a, 1] * ny + cv[a, 2] * nz
            coef = 6.0 * math.pi * mu * cr[a] * cr[a] * (1.0 / he - 1.0 / h_c)
            if cap > 0.0:
                coef = min(coef, cap * pm[cpar[a]])
            s = -coef * vn
            _add_force(cpar[a], s * nx, s * ny, s * nz, cx[a], px, period, force, torque)
