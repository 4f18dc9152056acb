"""Decomposition-independent reductions for series.csv.

A floating-point sum depends on the order of its terms, so a plain allreduce gives results
that differ in the last bits between rank counts. `exact_sum` rounds every term to a fixed
binary grid chosen from the global maximum (2^-52 of it), then adds integers: exactly, in
any order. The result is the same on any decomposition and within about sqrt(N) 2^-53 of
the true sum.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from parlbm.flags import FLUID, INTERFACE
from parlbm.lattice import Q

_SPLIT = 26  # each term is hi * 2^26 + lo with |hi|, |lo| < 2^27: int64 sums of 2^36 terms cannot overflow


def exact_sum(comm, values) -> float:
    """Sum of `values` (any shape, this rank's part) over all ranks, independent of the
    decomposition. Collective."""
    from mpi4py import MPI

    v = np.asarray(values, dtype=np.float64).ravel()
    vmax = comm.allreduce(float(np.abs(v).max()) if v.size else 0.0, op=MPI.MAX)
    if vmax == 0.0 or not math.isfinite(vmax):
        return comm.allreduce(float(v.sum()))  # zero, or NaN/inf: no exactness to keep
    scale_exp = 52 - math.frexp(vmax)[1]  # vmax * 2^scale_exp < 2^52
    q = np.rint(np.ldexp(v, scale_exp)).astype(np.int64)
    hi = q >> _SPLIT
    lo = q - (hi << _SPLIT)
    # separate reductions: allreduce of a tuple would concatenate, not add
    total = (comm.allreduce(int(hi.sum())) << _SPLIT) + comm.allreduce(int(lo.sum()))
    return math.ldexp(float(total), -scale_exp) if abs(total) < 2**1000 else float(total) * 2.0**-scale_exp


@numba.njit(parallel=True, cache=True)
def cell_liquid_mass(F, base, G, shape, flag, mass, out):
    """Liquid mass of each interior cell (lattice units): the sum of the populations (in q
    order) for fluid cells, m for interface cells, 0 otherwise. Reads F copy `base`, flag and
    mass (flat, x fastest). Writes out (lx, ly, lz)."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    for k in numba.prange(1, nz - 1):
        for j in range(1, ny - 1):
            for i in range(1, nx - 1):
                x = i + nx * (j + ny * k)
                f = flag[x]
                s = 0.0
                if f == FLUID:
                    for q in range(Q):
                        s += F[base + q * G + x]
                elif f == INTERFACE:
                    s = mass[x]
                out[i - 1, j - 1, k - 1] = s
