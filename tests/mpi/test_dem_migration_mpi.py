"""decomposition.migration on 2+ ranks: ownership after migration and the ghost sets
(faces, edges, corners, periodic images) against a prediction from the global particle list.

Run: NUMBA_NUM_THREADS=1 timeout -k 5 120 mpiexec -n 3 python -m pytest --with-mpi tests/mpi/test_dem_migration_mpi.py
"""
import numpy as np
import pytest
from mpi4py import MPI

from decomposition.cartesian import ProcessGrid
from decomposition.migration import Migrator

pytestmark = [pytest.mark.mpi(min_size=2), pytest.mark.timeout(60)]
SHAPE, DX, WIDTH = (12, 9, 10), 0.1, 0.25
DTYPE = np.dtype([("id", np.int64), ("x", np.float64, (3,)), ("payload", np.float64, (5,))])


def world(n=600, seed=4):
    rng = np.random.default_rng(seed)
    rec = np.zeros(n, DTYPE)
    rec["id"] = np.arange(n)
    rec["x"] = rng.random((n, 3)) * np.array(SHAPE) * DX
    rec["payload"] = rng.random((n, 5))
    return rec


def expected_ghosts(m, rec):
    """(id, shifted position) of every image within WIDTH of my block that another block owns
    (or that I own, shifted by a nonzero periodic image)."""
    L = m.length
    out = []
    owners = m.owners(rec["x"])
    for s in np.ndindex(3, 3, 3):
        shift = (np.array(s) - 1) * L
        if np.any(shift[~np.array(m.grid.periodic)] != 0):
            continue
        xs = rec["x"] + shift
        inside = np.all((xs >= m.lo - WIDTH) & (xs < m.hi + WIDTH), axis=1)
        mine = owners == m.grid.rank
        take = inside & ~(mine & np.all(shift == 0))
        out += [(int(i), tuple(np.round(x, 12))) for i, x in zip(rec["id"][take], xs[take])]
    return sorted(out)


@pytest.mark.parametrize("periodic", [(True, True, True), (False, True, False)])
@pytest.mark.parametrize("dims", ["auto", "two"])
def test_migrate_and_ghosts(periodic, dims):
    comm = MPI.COMM_WORLD
    if dims == "two":
        dims = [comm.size // 2 if comm.size % 2 == 0 else comm.size, 2 if comm.size % 2 == 0 else 1, 1]
    grid = ProcessGrid(comm, SHAPE, periodic, dims)
    m = Migrator(grid, DX)
    allrec = world()
    # start from a wrong distribution: each particle sits on the owner of a point displaced by
    # up to half the smallest block in every axis (a face, edge or corner neighbour of its
    # true owner, since a particle moves at most one block per step); migrate once
    half = 0.49 * (np.array(SHAPE) // np.array(grid.dims)) * DX
    rng = np.random.default_rng(7)
    shift = rng.integers(-1, 2, size=(len(allrec), 3)) * half
    L = np.array(SHAPE) * DX
    moved = np.clip(allrec["x"] + shift, 0.0, np.nextafter(L, 0.0))
    start = allrec[m.owners(moved) == comm.rank]
    owners = m.owners(start["x"])
    assert set(owners[owners != comm.rank]) <= set(m.peers)
    assert comm.allreduce(int((owners != comm.rank).sum())) > 0  # something does migrate
    keep, arrivals = m.migrate(start, owners)
    mine = np.concatenate([start[keep], arrivals])
    assert np.all(m.owners(mine["x"]) == comm.rank)
    ids = np.concatenate(comm.allgather(mine["id"]))
    assert np.array_equal(np.sort(ids), allrec["id"])
    got = m.ghosts(mine["x"], WIDTH, lambda rows: mine[rows])
    have = sorted((int(i), tuple(np.round(x, 12))) for i, x in zip(got["id"], got["x"]))
    assert have == expected_ghosts(m, allrec)
    # the payload travels unchanged
    by_id = {int(r["id"]): r["payload"] for r in allrec}
    assert all(np.array_equal(r["payload"], by_id[int(r["id"])]) for r in got)


def link_terms(n_particles, k=12, seed=11):
    """Each particle's terms (a coupling's link forces): k terms at points within WIDTH/2 of
    its centre, of magnitudes from 1e-6 to 1e3 (where the order of a float sum shows)."""
    rng = np.random.default_rng(seed)
    offset = (rng.random((n_particles, k, 3)) - 0.5) * WIDTH
    value = rng.standard_normal((n_particles, k, 3)) * 10.0 ** rng.uniform(-6, 3, (n_particles, k, 1))
    return offset, value


@pytest.mark.parametrize("periodic", [(True, True, True), (False, True, False)])
@pytest.mark.parametrize("cuts", ["equal", "uneven"])
def test_return_sums_exact_on_any_decomposition(periodic, cuts):
    """Terms computed where their point lies (by the owner of that point: the particle's owner
    or a rank holding it as a ghost) and returned to the owner: the sums have the bits of the
    one-rank answer, for equal and uneven blocks."""
    comm = MPI.COMM_WORLD
    allrec = world(n=300)
    offset, value = link_terms(len(allrec))
    L = np.array(SHAPE) * DX

    def run(c):
        dims = [c.size, 1, 1]
        cut = None
        if cuts == "uneven" and c.size > 1:
            first = 3  # 0.3 m: at least the ghost width
            cut = ([0] + [first + (SHAPE[0] - first) * r // (c.size - 1) for r in range(c.size)], (0, SHAPE[1]),
                   (0, SHAPE[2]))
        m = Migrator(ProcessGrid(c, SHAPE, periodic, dims, cut), DX)
        mine = allrec[m.owners(allrec["x"]) == c.rank]
        ghosts = m.ghosts(mine["x"], WIDTH, lambda rows: mine[rows])

        def terms_at(rec, shifted_x):
            """The terms whose point (the record's position + offset) lies in my block."""
            rows, vals = [], []
            for r, (i, x) in enumerate(zip(rec["id"], shifted_x)):
                pts = x + offset[i]
                inside = np.all((pts >= m.lo) & (pts < m.hi), axis=1)
                if not periodic[0]:
                    inside &= (pts[:, 0] >= 0) & (pts[:, 0] < L[0])
                for t in np.flatnonzero(inside):
                    rows.append(r)
                    vals.append(value[i, t])
            return np.array(rows, np.int64), np.array(vals).reshape(-1, 3)

        orows, oterms = terms_at(mine, mine["x"])
        grows, gterms = terms_at(ghosts, ghosts["x"])
        sums = m.return_sums(mine["id"], orows, oterms, ghosts["id"], grows, gterms)
        got = c.allgather((mine["id"], sums))
        ids = np.concatenate([g[0] for g in got])
        o = np.argsort(ids)
        return ids[o], np.concatenate([g[1] for g in got])[o]

    ids1, ref = run(MPI.COMM_SELF)
    ids, par = run(comm)
    assert np.array_equal(ids, ids1) and np.array_equal(ids, allrec["id"])
    assert np.array_equal(par, ref)
    # and the sums are the sums of the terms that lie in the domain (to rounding)
    want = np.zeros_like(ref)
    for i in range(len(allrec)):
        pts = allrec["x"][i] + offset[i]
        ok = np.all((pts >= 0) | np.array(periodic), axis=1) & np.all((pts < L) | np.array(periodic), axis=1)
        want[i] = value[i][ok].sum(axis=0)
    assert np.allclose(par, want, rtol=1e-12, atol=1e-12 * np.abs(value).max())
