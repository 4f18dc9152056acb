"""Free-surface kernels (mass tracking, Koerner et al. 2005 / Thuerey 2007).

Cell flags: parlbm.flags (GAS, FLUID, INTERFACE, SOLID, PARTICLE and, during a conversion
pass, TO_FLUID, TO_GAS, NEW_IF, IF_FROM_FLUID, REVERTED).

Mass bookkeeping: total mass = sum over fluid cells of rho (= sum of their populations) +
sum over interface cells of m. Interface cells exchange mass with fluid and interface
neighbours through the populations crossing each link (alpha = 1 fluid, mean fill for
interface, 0 gas), and through their wall links what the link brings in minus what leaves
into it (kernels.boundary.fill_links): 0 for no-slip; for a free-slip wall the population
reflected from the neighbour s along the wall, so the pair (x, s) exchanges mass as
neighbours do; for an open face the inflow, booked in boundary_mass_in. The exchange is
antisymmetric per link pair, so it conserves mass to round-off. Converted cells hand their
excess (m - rho when filled, m when emptied) in equal shares to the neighbours that are
interface cells after the conversion; receivers gather their shares (a deterministic sum in
direction order, independent of the decomposition). Gas links are reconstructed at the gas
pressure taken at the surface (kernels.boundary.surface_plane, gas_link_density).
F layout and cell numbering: see codegen.py (x fastest; `base` = 19 G copy). Per-cell
fields (flag, mass, phi, ...) are passed as flat views of the Fortran-ordered ghosted arrays,
indexed by the same flat cell index; `shape` is the ghosted block shape.
"""
import re

import numba
import numpy as np

from parlbm.kernels.boundary import (cell_density, cell_moments, gas_link, gas_link_density, prefetch_cell,
                                     sum_lines, surface_plane)
from parlbm.kernels.codegen import collide_lines, moments_lines
from parlbm.kernels.prefetch import prefetch_read, prefetch_write
from parlbm.lattice import C, OPPOSITE, W
from parlbm.rheology import P_MAGIC, P_TAU0

from parlbm.flags import (FLUID, GAS, IF_FROM_FLUID, INTERFACE, NEW_IF, PARTICLE, REVERTED, SOLID,  # noqa: F401
                          TO_FLUID, TO_GAS)

AHEAD = 16  # kernels over the interface cells ask for the populations of the cell this far ahead

_C = C.copy()
_OPP = OPPOSITE.copy()
_W = W.copy()


@numba.njit(inline="always")
def _off(q, sx, sy, sz):
    return _C[q, 0] * sx + _C[q, 1] * sy + _C[q, 2] * sz


@numba.njit(inline="always")
def _feq(q, rho, ux, uy, uz):
    cu = _C[q, 0] * ux + _C[q, 1] * uy + _C[q, 2] * uz
    return _W[q] * rho * (1.0 + 3.0 * cu + 4.5 * cu * cu - 1.5 * (ux * ux + uy * uy + uz * uz))


def _off_src(q: int) -> str:
    """Source text of the flat offset of c_q (strides sx, sy, sz)."""
    return f"({int(C[q, 0])} * sx + {int(C[q, 1])} * sy + {int(C[q, 2])} * sz)"


def _exchange_lines(store_gas: bool) -> list[str]:
    """Body lines (8-space indent, in the loop over the listed cells t, x = cells[t]) of the
    mass exchange and gas reconstruction of interface cell x: its own populations o0..o18
    (for its velocity and the populations it sends out), the 19 it pulls into f0..f18 (the
    gas ones reconstructed), mass[x] and rho_in[x] updated; `store_gas`: the reconstructed
    ones also written into the gas slots the cell pulls (for the stream-collide kernels).
    Unrolled over q: the populations stay in scalars (a loop would load them again after every
    gas-slot store, which the compiler must assume may alias them). Same operations in the
    same order as the loop over q it replaced (moments as in boundary.cell_moments): the same
    bits."""
    L = ["        if t + AHEAD < n:",  # the loads of a later cell overlap this one's work
         "            xa = cells[t + AHEAD]",
         "            prefetch_cell(F, src, G, xa)",
         "            prefetch_read(phi, xa)",
         "            prefetch_write(mass, xa)"]
    L += [f"            prefetch_read(F, src + {q} * G + xa - {_off_src(q)})" for q in range(1, 19)]
    L += [f"        o{q} = F[src + {q} * G + x]" for q in range(19)]
    L += [re.sub(r"\bf(\d+)\b", r"o\1", line) for line in sum_lines("        ", "r0")]
    L += ["        vx = (jx - 0.5 * r0 * gx) / r0",
          "        vy = (jy - 0.5 * r0 * gy) / r0",
          "        vz = (jz - 0.5 * r0 * gz) / r0",
          "        dm = 0.0",
          "        phx = phi[x]",
          "        usq = 1.5 * (vx * vx + vy * vy + vz * vz)",
          "        k, nx, ny, nz, d = surface_plane(flag, phi, x, sx, sy, sz, gx, gy, gz)",
          "        f0 = o0",
          "        rs = f0"]  # the density the cell streams in: its pulled populations summed in q order
    for q in range(1, 19):
        qb = int(OPPOSITE[q])
        L += [f"        y = x - {_off_src(q)}",
              "        fy = flag[y]",
              "        if fy == GAS:",
              f"            f{q} = gas_link({q}, gas_link_density({q}, rho_gas, k, nx, ny, nz, d), vx, vy, vz, usq, o{qb})"]
        if store_gas:
            L.append(f"            F[src + {q} * G + y] = f{q}")
        L += ["        else:",
              f"            f{q} = F[src + {q} * G + y]",
              "            if fy == FLUID:",
              f"                dm += f{q} - o{qb}",
              "            elif fy == INTERFACE:",
              f"                dm += 0.5 * (phx + phi[y]) * (f{q} - o{qb})",
              f"        rs = rs + f{q}"]
    L.append("        mass[x] += dm + wall_dm[x]")
    L.append("        rho_in[x] = rs")
    return L


_EXCHANGE_ARGS = "F, src, G, sx, sy, sz, cells, flag, mass, phi, wall_dm, rho_gas, gx, gy, gz, rho_in"


def _interface_exchange_source():
    """Source of interface_exchange (see _exchange_lines)."""
    lines = [f"def interface_exchange({_EXCHANGE_ARGS}):",
             "    n = cells.shape[0]",
             "    for t in numba.prange(n):",
             "        x = cells[t]"]
    return "\n".join(lines + _exchange_lines(True)) + "\n"


exec(compile(_interface_exchange_source(), __file__, "exec"))  # a real file name: numba can cache it
interface_exchange = numba.njit(parallel=True, cache=True)(interface_exchange)  # noqa: F821
interface_exchange.__doc__ = """Mass exchange and gas reconstruction of the listed interface cells (those the
    stream-collide kernels take: interface_exchange_collide does the others), before streaming.

    Reads F copy `src` (post-collision; solid slots filled), flag, phi (fill of the previous
    step, ghosts too). Writes rho_in[x], the density each listed cell streams in (its 19
    pulled populations, the gas ones reconstructed, summed in q order: the bits of the
    stream-collide kernels' rho), for mark.
    Adds to `mass` of the listed interface cells the mass crossing their links (alpha = 1
    from fluid, mean fill from interface, 0 from gas) and wall_dm, the mass of their wall
    links (set by Links.fill, kernels.boundary.fill_links), and writes into the gas
    slots they will pull, (q, x - c_q) of copy `src`, the reconstruction
    boundary.gas_link at the cell's velocity and the gas density taken at the surface
    (boundary.surface_plane, gas_link_density: the gas pressure acts where the fill puts the
    surface, not half a cell beyond the interface cell). Each gas slot
    is pulled by one cell only, so the streaming kernels then treat an interface cell like
    a fluid cell."""


def _collide_lines() -> list[str]:
    """Body lines (8-space indent) colliding interface cell x from its pulled populations
    f0..f18 into F copy `dst`: the moments and the TRT + Guo collision of the stream-collide
    kernels (codegen.moments_lines, codegen.collide_lines: one source, the same bits), with
    the interface's own force switch and relaxation time."""
    L = []
    L.append("        nfluid = 0")  # counted without a branch per neighbour (their flags are random)
    L += [f"        nfluid += flag[x - {_off_src(q)}] == FLUID" for q in range(1, 19)]
    L += [
        "        # Interface cells with no fluid neighbour (droplets, film tips) cannot move their mass",
        "        # by themselves; under gravity alone their velocity would grow without bound, so they",
        "        # take no body force and move with their neighbours.",
        "        g_on = 1.0 if nfluid > 0 else 0.0",
        "        gxl = gx * g_on",
        "        gyl = gy * g_on",
        "        gzl = gz * g_on",
        "        wp = omp",
        "        wm = omm",
        "        if model_id >= 0:",
        "            # The stress of an interface cell is not resolved (a third of its links are",
        "            # reconstructed from the gas, and its own strain rate would make it an unyielded",
        "            # skin): it takes the mean relaxation time of its fluid neighbours in this step",
        "            # (or the plastic / reference value), like the bulk just beneath it.",
        "            ts = 0.0",
        "            nt = 0",
        "            for q in range(1, 19):",
        "                y = x - _off(q, sx, sy, sz)",
        "                if flag[y] == FLUID:",
        "                    ts += tau[y]",
        "                    nt += 1",
        "            tl = ts / nt if nt > 0 else rparams[P_TAU0]",
        "            tau[x] = tl",
        "            clipped[t] = 0",
        "            wp = 1.0 / tl",
        "            wm = 1.0 / (0.5 + rparams[P_MAGIC] / (tl - 0.5)) if trt else wp",
        "        sp = 1.0 - 0.5 * wp",
        "        sm = 1.0 - 0.5 * wm",
    ]
    L += moments_lines("        ", ("gxl", "gyl", "gzl"))
    L += collide_lines(0, 0, "        ", ("wp", "wm", "sp", "sm"), store=lambda q: f"dst + {q} * G + x")
    return L


def _interface_exchange_collide_source():
    """Source of interface_exchange_collide: _exchange_lines (without the gas-slot stores:
    the pulled populations stay in registers) then _collide_lines, in one pass over the cells."""
    lines = [f"def interface_exchange_collide({_EXCHANGE_ARGS}, dst, omp, omm, tau, rparams, model_id,",
             "                               trt, clipped):",
             "    n = cells.shape[0]",
             "    for t in numba.prange(n):",
             "        x = cells[t]"]
    return "\n".join(lines + _exchange_lines(False) + _collide_lines()) + "\n"


exec(compile(_interface_exchange_collide_source(), __file__, "exec"))  # a real file name: numba can cache it
interface_exchange_collide = numba.njit(parallel=True, cache=True)(interface_exchange_collide)  # noqa: F821
interface_exchange_collide.__doc__ = """Mass exchange, gas reconstruction, streaming and collision of the listed interface cells,
    those the stream-collide kernels do not take: cells without a fluid neighbour, and every
    interface cell of a scene with a rheology. What interface_exchange does (the gas
    populations are pulled from registers, not stored), then the collision into copy `dst`:
    TRT (BGK when omm == omp) with Guo forcing of the force rho g. With a rheology (model_id
    >= 0) the relaxation time is the mean of the fluid neighbours' (stored in the stateful
    flat `tau`, written by the stream-collide kernels, which run first); clipped[t] = 0 (never
    clipped). Otherwise omp, omm are used.
    """


@numba.njit(parallel=True, cache=True)
def mark(rho_in, shape, cells, flag, mass, phi, eps, lonely, new, conv):
    """Mark interface cells to convert. Reads rho_in (the density each listed cell streamed in
    this step: interface_exchange), mass, flag. Writes flag of the
    listed cells: filled (m > (1 + eps) rho) -> TO_FLUID; emptied (m < -eps rho) -> TO_GAS.
    An interface cell with no gas neighbour fills whatever its mass (else a half-full cell
    enclosed by liquid never fills: net flux zero at rest; its deficit goes to the neighbours,
    and with no interface neighbour to take it, excess_shares leaves it interface),
    one with no fluid neighbour and m < lonely rho empties (removes stray interface cells,
    Thuerey 2007), and so does an isolated one (no liquid neighbour: a one-cell droplet).
    Writes phi = m / rho of the cells that stay interface (the converted ones and their
    neighbours get theirs in gather_and_finalise) and the marked cells into `conv`, in list
    order. `new` (uint8, at least len(cells)) is scratch space. Returns the number marked."""
    sx, sy, sz = 1, shape[0], shape[0] * shape[1]
    n = cells.shape[0]
    for t in numba.prange(n):
        x = cells[t]
        if t + AHEAD < n:
            xa = cells[t + AHEAD]
            prefetch_read(rho_in, xa)
            prefetch_read(mass, xa)
            prefetch_write(phi, xa)
        if flag[x] != INTERFACE:  # covered by a particle since the lists were made (the coupling's map)
            new[t] = INTERFACE
            continue
        rho = rho_in[x]
        m = mass[x]
        seen = 0  # bit f set: a neighbour with flag f (no branch per neighbour: their flags are random)
        for q in range(1, 19):
            seen |= 1 << flag[x - _off(q, sx, sy, sz)]
        has_gas = (seen >> GAS) & 1 != 0
        has_fluid = (seen >> FLUID) & 1 != 0
        has_interface = (seen >> INTERFACE) & 1 != 0
        v = INTERFACE
        if m > (1.0 + eps) * rho or not has_gas:
            v = TO_FLUID
        elif m < -eps * rho or (not has_fluid and m < lonely * rho) or not (has_fluid or has_interface):
            v = TO_GAS
        else:
            phi[x] = m / rho
        new[t] = v
    nc = 0
    for t in range(cells.shape[0]):
        if new[t] != INTERFACE:
            flag[cells[t]] = new[t]
            conv[nc] = cells[t]
            nc += 1
    return nc


@numba.njit(inline="always")
def _has_neighbour(flag, x, value, sx, sy, sz):
    for q in range(1, 19):
        if flag[x - _off(q, sx, sy, sz)] == value:
            return True
    return False


@numba.njit(inline="always")
def _add_neighbours(x, nx, ny, nz, mark_buf, band, nb):
    k = x // (nx * ny)
    j = (x - k * nx * ny) // nx
    i = x - k * nx * ny - j * nx
    for q in range(19):
        a = i - _C[q, 0]
        b = j - _C[q, 1]
        c = k - _C[q, 2]
        if a < 1 or a > nx - 2 or b < 1 or b > ny - 2 or c < 1 or c > nz - 2:
            continue
        y = a + nx * (b + ny * c)
        if mark_buf[y] == 0:
            mark_buf[y] = 1
            band[nb] = y
            nb += 1
    return nb


@numba.njit(cache=True)
def build_band(shape, conv, ghosts, flag, mark_buf, band):
    """The conversion band: the marked interior cells `conv` and the interior neighbours of
    every marked cell, of this block or of its ghost layer (`ghosts`: the ghost interface
    cells, which a neighbour rank may have marked), each once. Every cell a conversion can
    change lies in it. Call it after the ghost flags are refreshed. Uses mark_buf (uint8,
    zero on entry and on return). Returns the band length."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    nb = 0
    for t in range(conv.shape[0]):
        nb = _add_neighbours(conv[t], nx, ny, nz, mark_buf, band, nb)
    for t in range(ghosts.shape[0]):
        f = flag[ghosts[t]]
        if f == TO_FLUID or f == TO_GAS:
            nb = _add_neighbours(ghosts[t], nx, ny, nz, mark_buf, band, nb)
    for t in range(nb):
        mark_buf[band[t]] = 0
    return nb


@numba.njit(parallel=True, cache=True)
def close_layer(shape, band, flag, out, filling):
    """Close the interface layer around this step's conversions, in the band cells. filling:
    GAS next to a TO_FLUID cell -> NEW_IF, TO_GAS next to a TO_FLUID cell -> INTERFACE (the
    filling wins); otherwise (after the flags of the filling travelled): FLUID next to a
    TO_GAS cell -> IF_FROM_FLUID. Reads flag; writes out, then copies it into flag (band)."""
    nx, ny = shape[0], shape[1]
    sx, sy, sz = 1, nx, nx * ny
    for t in numba.prange(band.shape[0]):
        x = band[t]
        f = flag[x]
        out[x] = f
        if filling:
            if (f == GAS or f == TO_GAS) and _has_neighbour(flag, x, TO_FLUID, sx, sy, sz):
                out[x] = NEW_IF if f == GAS else INTERFACE
        elif f == FLUID and _has_neighbour(flag, x, TO_GAS, sx, sy, sz):
            out[x] = IF_FROM_FLUID
    for t in numba.prange(band.shape[0]):
        flag[band[t]] = out[band[t]]


@numba.njit(inline="always")
def _is_source(f):
    return f == FLUID or f == INTERFACE or f == TO_FLUID or f == IF_FROM_FLUID


@numba.njit(inline="always")
def _is_receiver(f):
    return f == INTERFACE or f == NEW_IF or f == IF_FROM_FLUID


@numba.njit(inline="always")
def _feeds_new_interface(flag, x, offs):
    """Whether cell x is a source (init_new_interface) with a NEW_IF cell at x + offs[i]."""
    if not _is_source(flag[x]):
        return False
    for i in range(offs.shape[0]):
        if flag[x + offs[i]] == NEW_IF:
            return True
    return False


@numba.njit(cache=True)
def pack_source_moments(F, base, G, cells, offs, flag, buf):
    """For the ghost exchange of the moments init_new_interface reads: the cells x =
    cells[t] of a side's outer interior layer that are sources with a NEW_IF neighbour
    across that side (x + offs[i]: the neighbour rank's new interface cells, whose flags came
    in the last exchange), as (t, rho, jx, jy, jz) into buf, five values each. Every ghost
    moment a neighbour's init_new_interface reads is one of these (its NEW_IF cells are the
    ghosts at x + offs of this block); most steps there are none. Reads F copy `base`, flag.
    Returns the values written."""
    n = 0
    for t in range(cells.shape[0]):
        x = cells[t]
        if _feeds_new_interface(flag, x, offs):
            r, jx, jy, jz = cell_moments(F, base, G, x)
            buf[n] = t
            buf[n + 1] = r
            buf[n + 2] = jx
            buf[n + 3] = jy
            buf[n + 4] = jz
            n += 5
    return n


@numba.njit(cache=True)
def copy_source_moments(F, base, G, cells, offs, flag, images, mom):
    """pack_source_moments for a periodic image within the block: the moments of cells[t]
    into mom[c * G + images[t]] (its ghost image) directly."""
    for t in range(cells.shape[0]):
        x = cells[t]
        if _feeds_new_interface(flag, x, offs):
            r, jx, jy, jz = cell_moments(F, base, G, x)
            y = images[t]
            mom[y] = r
            mom[G + y] = jx
            mom[2 * G + y] = jy
            mom[3 * G + y] = jz


@numba.njit(cache=True)
def unpack_source_moments(buf, n, ghosts, G, mom):
    """The receiving side of pack_source_moments: entry (t, rho, jx, jy, jz) into mom[c * G +
    ghosts[t]] (ghosts: the side's ghost cells, in the order of the sender's cells).
    Returns False if an index is out of range."""
    for i in range(0, n, 5):
        t = np.int64(buf[i])
        if t < 0 or t >= ghosts.shape[0]:
            return False
        y = ghosts[t]
        mom[y] = buf[i + 1]
        mom[G + y] = buf[i + 2]
        mom[2 * G + y] = buf[i + 3]
        mom[3 * G + y] = buf[i + 4]
    return True


@numba.njit(cache=True)
def pack_interface_fill(cells, flag, mass, phi, buf):
    """(mass, phi) of the INTERFACE cells among `cells` (a side's outer interior layer) into
    buf, two values each: after the conversions the ghosts of the other cells follow from
    their flags (unpack_interface_fill). Returns the values written."""
    n = 0
    for t in range(cells.shape[0]):
        x = cells[t]
        if flag[x] == INTERFACE:
            buf[n] = mass[x]
            buf[n + 1] = phi[x]
            n += 2
    return n


@numba.njit(cache=True)
def unpack_interface_fill(ghosts, flag, mass, phi, buf):
    """The receiving side of pack_interface_fill, by the ghosts' flags (which came first):
    an INTERFACE ghost takes its (mass, phi), a FLUID one phi 1, a GAS one mass and phi 0,
    the others (solid, particle) phi 0: what the conversions leave in those cells (a fluid
    cell's mass is not read: its density is its populations'). Returns the values read."""
    n = 0
    for t in range(ghosts.shape[0]):
        y = ghosts[t]
        f = flag[y]
        if f == INTERFACE:
            mass[y] = buf[n]
            phi[y] = buf[n + 1]
            n += 2
        elif f == FLUID:
            phi[y] = 1.0
        else:
            phi[y] = 0.0
            if f == GAS:
                mass[y] = 0.0
    return n


@numba.njit(inline="always")
def _is_ghost(y, nx, ny, nz):
    k = y // (nx * ny)
    j = (y - k * nx * ny) // nx
    i = y - k * nx * ny - j * nx
    return i == 0 or i == nx - 1 or j == 0 or j == ny - 1 or k == 0 or k == nz - 1


@numba.njit(parallel=True, cache=True)
def init_new_interface(F, base, G, shape, band, flag, mom):
    """Populations of NEW_IF band cells = f_eq(mean rho, mean u) of their neighbours that
    hold liquid (fluid, interface, filling). Reads F copy `base` of interior cells and, for
    ghost cells, their moments in mom (pack_source_moments; exchanged), flag.
    Writes F copy `base` of the NEW_IF cells."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    sx, sy, sz = 1, nx, nx * ny
    for t in numba.prange(band.shape[0]):
        x = band[t]
        if flag[x] != NEW_IF:
            continue
        n = 0
        rs = 0.0
        us = 0.0
        vs = 0.0
        ws = 0.0
        for q in range(1, 19):
            y = x - _off(q, sx, sy, sz)
            if not _is_source(flag[y]):
                continue
            if _is_ghost(y, nx, ny, nz):
                r, jx, jy, jz = mom[y], mom[G + y], mom[2 * G + y], mom[3 * G + y]
            else:
                r, jx, jy, jz = cell_moments(F, base, G, y)
            n += 1
            rs += r
            us += jx / r
            vs += jy / r
            ws += jz / r
        rho = rs / n
        ux = us / n
        uy = vs / n
        uz = ws / n
        for q in range(19):
            F[base + q * G + x] = _feq(q, rho, ux, uy, uz)


@numba.njit(parallel=True, cache=True)
def excess_shares(F, base, G, shape, band, flag, mass, share):
    """Excess mass share of each converted band cell: (m - rho) for TO_FLUID, m for TO_GAS,
    divided by the number of receiving neighbours (interface after the conversion).
    A TO_FLUID cell with no receiver keeps its excess by scaling its populations to rho = m
    when m >= rho, and is REVERTED (stays interface, populations as they are) when m < rho; a
    TO_GAS cell with none is REVERTED: it stays interface, its populations reset to rest.
    Reads F, flag, mass. Writes share (band cells; 0 if not converted), F of scaled and
    reverted cells, flag of reverted cells."""
    nx, ny = shape[0], shape[1]
    sx, sy, sz = 1, nx, nx * ny
    for t in numba.prange(band.shape[0]):
        x = band[t]
        f = flag[x]
        share[x] = 0.0
        if f != TO_FLUID and f != TO_GAS:
            continue
        n = 0
        for q in range(1, 19):
            if _is_receiver(flag[x - _off(q, sx, sy, sz)]):
                n += 1
        if f == TO_FLUID:
            rho = cell_density(F, base, G, x)
            if n == 0 and mass[x] < rho:
                # An enclosed pocket (no gas neighbour, nobody to take its deficit): scaling
                # its populations to rho = m would make a rarefaction that blows up (a gas
                # pocket closing at 0.1 fill gave rho 0.4). It stays interface as it is.
                flag[x] = REVERTED
            elif n == 0:
                s = mass[x] / rho
                for q in range(19):
                    F[base + q * G + x] *= s
            else:
                share[x] = (mass[x] - rho) / n
        else:
            if n == 0:
                # A stranded droplet: nobody can take its mass. It stays, at rest (equilibrium
                # at its density, u = 0), so gravity cannot accelerate it without bound.
                flag[x] = REVERTED
                rho = cell_density(F, base, G, x)
                for q in range(19):
                    F[base + q * G + x] = _W[q] * rho
            else:
                share[x] = mass[x] / n


@numba.njit(parallel=True, cache=True)
def gather_and_finalise(F, base, G, shape, band, flag, mass, share, flag_out, phi):
    """New flags and masses of the band cells: receivers add the shares of converted
    neighbours (direction order: deterministic); TO_FLUID -> FLUID (m = rho), TO_GAS -> GAS
    (m = 0), NEW_IF -> INTERFACE (m = shares), IF_FROM_FLUID -> INTERFACE (m = rho + shares),
    REVERTED -> INTERFACE. phi = m / rho for interface, 1 fluid, 0 otherwise.
    Reads F, flag, mass, share (ghosts complete). Writes flag (via flag_out), mass, phi."""
    nx, ny = shape[0], shape[1]
    sx, sy, sz = 1, nx, nx * ny
    for t in numba.prange(band.shape[0]):
        x = band[t]
        f = flag[x]
        if f == GAS or f == SOLID or f == PARTICLE:
            flag_out[x] = f
            phi[x] = 0.0
            if f == GAS:
                mass[x] = 0.0
            continue
        if f == FLUID:  # the mass of a fluid cell is its density: not stored
            flag_out[x] = FLUID
            phi[x] = 1.0
            continue
        rho = cell_density(F, base, G, x)
        if f == TO_FLUID:
            flag_out[x] = FLUID
            mass[x] = rho
            phi[x] = 1.0
            continue
        if f == TO_GAS:
            flag_out[x] = GAS
            mass[x] = 0.0
            phi[x] = 0.0
            continue
        got = 0.0
        if _is_receiver(f):
            for q in range(1, 19):
                y = x - _off(q, sx, sy, sz)
                fy = flag[y]
                if fy == TO_FLUID or fy == TO_GAS:
                    got += share[y]
        if f == NEW_IF:
            m = got
        elif f == IF_FROM_FLUID:
            m = rho + got
        else:
            m = mass[x] + got
        flag_out[x] = INTERFACE
        mass[x] = m
        phi[x] = m / rho
    for t in numba.prange(band.shape[0]):
        flag[band[t]] = flag_out[band[t]]


@numba.njit(inline="always")
def _ghost_interfaces(flag, flag64, lo, hi, ghosts, ng):
    """Appends the INTERFACE cells of flat indices [lo, hi) to ghosts; skips 8 cells at a
    time through flag64 (the flags as uint64 words) where no byte of a word is INTERFACE."""
    ones = np.uint64(0x0101010101010101)
    highs = np.uint64(0x8080808080808080)
    pattern = np.uint64(INTERFACE) * ones
    i = lo
    while i < hi:
        if i % 8 == 0 and i + 8 <= hi and (i >> 3) < flag64.shape[0]:
            v = flag64[i >> 3] ^ pattern  # a zero byte where the flag is INTERFACE
            if ((v - ones) & ~v & highs) == 0:
                i += 8
                continue
        if flag[i] == INTERFACE:
            ghosts[ng] = i
            ng += 1
        i += 1
    return ng


@numba.njit(inline="always")
def _scan(flag, flag64, i, end, value):
    """First flat index in [i, end) whose flag is not `value` (end if none), 8 cells at a
    time through flag64, the same bytes seen as uint64 words."""
    word = np.uint64(value) * np.uint64(0x0101010101010101)
    while i < end and i % 8 != 0:
        if flag[i] != value:
            return i
        i += 1
    while i + 8 <= end and flag64[i >> 3] == word:
        i += 8
    while i < end:
        if flag[i] != value:
            return i
        i += 1
    return end


@numba.njit(inline="always")
def _scan_row(flag, flag64, merge, row, nx, sx, sy, sz, run_start, run_len, icells, lone, joined, nr, ni, nl, nj, nf):
    """runs_and_interface on one row (flat index of its i = 0 cell); returns the counters."""
    i = 1
    s = -1  # start of the open run
    while i < nx - 1:
        x = row + i
        f = flag[x]
        if f == GAS:
            if s >= 0:
                run_start[nr] = row + s
                run_len[nr] = i - s
                nr += 1
                s = -1
            i = _scan(flag, flag64, row + i + 1, row + nx - 1, GAS) - row
            continue
        if f == FLUID:
            if s < 0:
                s = i
            e = _scan(flag, flag64, row + i + 1, row + nx - 1, FLUID) - row
            nf += e - i
            i = e
            continue
        inrun = False
        if f == INTERFACE:
            icells[ni] = x
            ni += 1
            if merge and _has_neighbour(flag, x, FLUID, sx, sy, sz):
                inrun = True
                joined[nj] = x
                nj += 1
            else:
                lone[nl] = x
                nl += 1
        if inrun and s < 0:
            s = i
        elif not inrun and s >= 0:
            run_start[nr] = row + s
            run_len[nr] = i - s
            nr += 1
            s = -1
        i += 1
    if s >= 0:
        run_start[nr] = row + s
        run_len[nr] = nx - 1 - s
        nr += 1
    return nr, ni, nl, nj, nf


@numba.njit(parallel=True, cache=True)
def runs_and_interface(shape, flag, flag64, merge, run_start, run_len, icells, lone, joined, ghosts, cell_x,
                       plane_start, wet, other, row_lo, row_hi, skip, live, todo):
    """Runs along x of the cells the generated kernels stream and collide, the list of
    INTERFACE cells (interior), in (k, j, i) order, and the INTERFACE cells of the ghost
    layer. `flag64` views the flags' first len // 8 * 8 bytes as uint64. Runs hold FLUID
    cells and, with `merge`, the INTERFACE cells that have a FLUID neighbour (also listed in
    `joined`: interface_exchange takes them); `lone` gets the other interface cells
    (interface_exchange_collide takes them). Writes into the preallocated arrays (run_start,
    run_len: at least nz * ny * (nx // 2 + 1); icells, lone, joined: the cell count); returns
    (runs, interface cells, lone cells, joined cells, ghost interface cells, fluid cells,
    wetted link cells). The wetted link cells: the indices c of the link cells (flat cell
    cell_x[c], sorted; those of plane k are [plane_start[k], plane_start[k + 1])) that are
    INTERFACE, or FLUID with other[c] (links that Links' runs do not take), into wet (as long
    as cell_x): Links.fill's fill_links visits only those. row_lo, row_hi [j + ny k] (interior
    rows): the span of flat cells from the row's first FLUID or INTERFACE cell to its last
    (0, 0 without): the cells whose wall runs Links.fill fills.

    live[k] (interior planes; in and out): whether plane k had FLUID or INTERFACE cells at
    the last call. With `skip`, a plane whose neighbours k - 1, k + 1 and itself had none is
    not scanned (nothing in it: new interface cells appear next to the last step's interface
    cells, or next to the ghost layer's, which count for their planes; the ghost planes
    count as live); live all 1 scans every plane. todo: scratch of nz.
    Threads scan z-planes (those to scan, in turn) into their own parts of the arrays,
    which are then compacted."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    sx, sy, sz = 1, nx, nx * ny
    rcap = ny * (nx // 2 + 1)  # runs of one plane at most
    counts = np.zeros((nz, 6), dtype=np.int64)
    ntodo = 0
    for k in range(1, nz - 1):
        if not skip or k == 1 or k == nz - 2 or live[k - 1] or live[k] or live[k + 1]:
            todo[ntodo] = k
            ntodo += 1
        else:  # dry: its rows' spans empty, its counts 0
            for j in range(1, ny - 1):
                row_lo[j + ny * k] = 0
                row_hi[j + ny * k] = 0
    for t in numba.prange(ntodo):
        k = todo[t]
        nr = k * rcap
        ni = k * nx * ny
        nl = ni
        nj = ni
        nf = 0
        for j in range(1, ny - 1):
            nr0, ni0 = nr, ni
            nr, ni, nl, nj, nf = _scan_row(flag, flag64, merge, nx * (j + ny * k), nx, sx, sy, sz, run_start,
                                           run_len, icells, lone, joined, nr, ni, nl, nj, nf)
            # the span of the row's liquid: its runs hold its FLUID cells, icells its INTERFACE ones
            lo, hi = 0, 0
            if nr > nr0:
                lo, hi = run_start[nr0], run_start[nr - 1] + run_len[nr - 1]
            if ni > ni0:
                if nr == nr0:
                    lo, hi = icells[ni0], icells[ni - 1] + 1
                else:
                    lo, hi = min(lo, icells[ni0]), max(hi, icells[ni - 1] + 1)
            row_lo[j + ny * k] = lo
            row_hi[j + ny * k] = hi
        counts[k, 0] = nr - k * rcap
        counts[k, 1] = ni - k * nx * ny
        counts[k, 2] = nl - k * nx * ny
        counts[k, 3] = nf
        counts[k, 5] = nj - k * nx * ny
        nw = plane_start[k]
        for c in range(plane_start[k], plane_start[k + 1]):
            f = flag[cell_x[c]]
            if f == INTERFACE or (f == FLUID and other[c]):
                wet[nw] = c
                nw += 1
        counts[k, 4] = nw - plane_start[k]
    nr = 0
    ni = 0
    nl = 0
    nj = 0
    nf = 0
    nw = 0
    for k in range(1, nz - 1):  # compact in plane order (moves go down only)
        for t in range(counts[k, 0]):
            run_start[nr + t] = run_start[k * rcap + t]
            run_len[nr + t] = run_len[k * rcap + t]
        for t in range(counts[k, 1]):
            icells[ni + t] = icells[k * nx * ny + t]
        for t in range(counts[k, 2]):
            lone[nl + t] = lone[k * nx * ny + t]
        for t in range(counts[k, 5]):
            joined[nj + t] = joined[k * nx * ny + t]
        for t in range(counts[k, 4]):
            wet[nw + t] = wet[plane_start[k] + t]
        nw += counts[k, 4]
        nr += counts[k, 0]
        ni += counts[k, 1]
        nl += counts[k, 2]
        nj += counts[k, 5]
        nf += counts[k, 3]
    for k in range(1, nz - 1):
        live[k] = 1 if (counts[k, 0] > 0 or counts[k, 1] > 0) else 0
    ng = 0
    for k in range(nz):
        for j in range(ny):
            row = nx * (j + ny * k)
            if k == 0 or k == nz - 1 or j == 0 or j == ny - 1:
                ng = _ghost_interfaces(flag, flag64, row, row + nx, ghosts, ng)
            else:
                ng = _ghost_interfaces(flag, flag64, row, row + 1, ghosts, ng)
                ng = _ghost_interfaces(flag, flag64, row + nx - 1, row + nx, ghosts, ng)
    for t in range(ng):  # a neighbour's interface cell can convert my cells of its plane and the next
        live[ghosts[t] // sz] = 1
    return nr, ni, nl, nj, ng, nf, nw
