"""The cheap rebuild after a particle map: Fluid.rebuild_runs (kernels.boundary.flag_runs)
gives the runs of a full Fluid.rebuild, and the wall links (boundaries.Links) do not depend
on which cells are particle cells, so a particle move never rebuilds them. Serial."""
from types import SimpleNamespace

import numpy as np
from mpi4py import MPI

from decomposition.cartesian import ProcessGrid, Subdomain
from parlbm import boundaries
from parlbm.flags import FLUID, PARTICLE, SOLID
from parlbm.fluid import Fluid
from parlbm.kernels import boundary as kb
from parlbm.lattice import C


def walled_table():
    """Faces: x_min no-slip, x_max free slip, y_min velocity, y_max outflow, z_min pressure,
    z_max no-slip; one obstacle (id 7)."""
    n = 8
    kind = np.array([0, kb.NO_SLIP, kb.FREE_SLIP, kb.VELOCITY, kb.OUTFLOW, kb.PRESSURE, kb.NO_SLIP, kb.NO_SLIP])
    u = np.zeros((n, 3))
    u[3] = (0.01, 0.0, 0.002)
    rho = np.ones(n)
    rho[5] = 1.001
    return SimpleNamespace(kind=kind, u=u, rho=rho, face_axis=np.array([-1, 0, 0, 1, 1, 2, 2, -1]),
                           face_inward=np.array([0, 1, -1, 1, -1, 1, -1, 0]), names=[""] * n)


def walled_fluid(shape=(20, 17, 15)):
    grid = ProcessGrid(MPI.COMM_SELF, shape, (False, False, False))
    sub = Subdomain(grid)
    gs = sub.ghosted_shape
    flag = np.full(gs, FLUID, dtype=np.uint8, order="F")
    bid = np.zeros(gs, dtype=np.int16, order="F")
    for f in range(6):
        a, hi = f // 2, f % 2
        sl = [slice(None)] * 3
        sl[a] = gs[a] - 1 if hi else 0
        flag[tuple(sl)] = SOLID
        bid[tuple(sl)] = f + 1
    flag[8:11, 5:9, 1:6] = SOLID  # an obstacle on the floor
    bid[8:11, 5:9, 1:6] = 7
    return Fluid(sub, flag, bid, walled_table(), 0.8, "trt")


def link_arrays(links):
    return {k: v for k, v in vars(links).items() if isinstance(v, np.ndarray)}


def spheres_mask(shape, centres, r):
    X, Y, Z = np.meshgrid(*(np.arange(s) + 0.5 for s in shape), indexing="ij")
    m = np.zeros(shape, bool)
    for c in centres:
        m |= (X - c[0]) ** 2 + (Y - c[1]) ** 2 + (Z - c[2]) ** 2 < r * r
    return m


def test_cheap_rebuild_gives_the_full_rebuild():
    fl = walled_fluid()
    before = link_arrays(fl.links)
    rng = np.random.default_rng(5)
    inner = (slice(1, -1),) * 3
    for trial in range(6):
        # set particle cells (spheres touching walls and the obstacle), then clear some
        m = spheres_mask(fl.shape, rng.uniform(0, fl.shape, (3, 3)), rng.uniform(1.5, 5.0))
        m &= fl.flag != SOLID
        fl.flag[m & (fl.flag == FLUID)] = PARTICLE
        if trial % 2:
            clear = spheres_mask(fl.shape, rng.uniform(0, fl.shape, (1, 3)), 4.0) & (fl.flag == PARTICLE)
            fl.flag[clear] = FLUID
        assert (fl.flag[inner] == PARTICLE).any()
        fl.rebuild_runs()
        cheap = (fl.run_start.copy(), fl.run_len.copy(), fl.run_chunk.copy(), fl.fluid_cells)
        links = fl.links
        fl.rebuild()
        assert np.array_equal(cheap[0], fl.run_start) and cheap[0].dtype == fl.run_start.dtype
        assert np.array_equal(cheap[1], fl.run_len) and cheap[1].dtype == fl.run_len.dtype
        assert np.array_equal(cheap[2], fl.run_chunk)
        assert cheap[3] == fl.fluid_cells == np.count_nonzero(fl.flag[inner] == FLUID)
        full = link_arrays(fl.links)
        assert set(full) == set(before)
        for k in full:  # the wall links of a full rebuild are those before any particle
            assert np.array_equal(full[k], before[k]), k
        fl.links = links
    fl.flag[fl.flag == PARTICLE] = FLUID
    fl.rebuild_runs()
    # the kernels' runs (kernels.boundary.vector_runs) cover the fluid runs' cells, those alone
    s, n = boundaries.fluid_runs(fl.flag)
    cells = lambda s, n: np.unique(np.concatenate([np.arange(a, a + b) for a, b in zip(s, n)]))  # noqa: E731
    assert np.array_equal(cells(s, n), cells(fl.run_start, fl.run_len))
    assert fl.fluid_cells == int(n.sum())


def test_particle_cells_leave_the_fluid_and_the_wall_forces_alone():
    """With particle cells next to the walls, fill writes the same slots for the fluid cells and
    the wall forces count the fluid cells' links only."""
    fl = walled_fluid()
    rng = np.random.default_rng(2)
    fl.initialise(rho=1.0 + 0.01 * rng.random(fl.shape), u=0.01 * rng.standard_normal(fl.shape + (3,)))
    F0 = fl.F.copy()
    forces0 = fl.obstacle_forces().copy()
    # particle cells along the obstacle and the x_min wall
    m = np.zeros(fl.shape, bool)
    m[1:3, 2:12, 1:9] = True
    m[7:12, 4:10, 6] = True
    m &= fl.flag == FLUID
    fl.flag[m] = PARTICLE
    fl.rebuild_runs()
    fl.F[:] = F0
    fl.fill_walls()
    # every slot a fluid cell pulls is the same as without the particles
    flat = fl.flag.ravel(order="F")
    x, q = fl.links.x, fl.links.q
    fluid = flat[x] == FLUID
    y = x - fl.links.off[q]
    base = fl.parity * 19 * fl.G
    assert np.array_equal(fl.F[base + q[fluid] * fl.G + y[fluid]], F0[base + q[fluid] * fl.G + y[fluid]])
    forces = fl.obstacle_forces()
    # the obstacle's force without the links of the particle cells
    expect = np.zeros_like(forces)
    from parlbm.lattice import C, OPPOSITE
    for l in np.flatnonzero(fluid):
        m_ = fl.F[base + OPPOSITE[q[l]] * fl.G + x[l]] + fl.F[base + q[l] * fl.G + y[l]]
        expect[fl.links.bid[l]] += m_ * C[OPPOSITE[q[l]]]
    assert np.allclose(forces, expect, rtol=1e-13, atol=1e-15)
    assert not np.allclose(forces[7], forces0[7])


def _link_groups(cp):
    """The moving links as {(fluid cell, particle): [q, ...] in link order} and the missing
    faces as a sorted list of (particle cell, q): flat cell indices, so that links made in two
    ways compare (the order of the groups in the list does not matter to the sums)."""
    from parlbm.kernels.coupling import FIRST, QMASK

    n = cp.n_links
    nx, ny = (int(v) for v in cp.dims[:2])
    off = C[:, 0] + C[:, 1] * nx + C[:, 2] * nx * ny
    x, q = cp.link_x[:n], cp.link_q[:n].astype(np.int64)
    groups, key = {}, None
    for l in range(n):
        y = int(x[l] - off[q[l] & QMASK])
        if q[l] >= FIRST:
            key = (int(x[l]), int(cp.pid[y]))
            assert key not in groups  # a group is one run of links
            groups[key] = []
        assert key == (int(x[l]), int(cp.pid[y]))
        groups[key].append(int(q[l] & QMASK))
    missing = sorted((int(a), int(b)) for a, b in zip(cp.miss_y[:cp.n_miss], cp.miss_q[:cp.n_miss]))
    return groups, missing


def test_updated_links_are_the_built_links():
    """At a map where cells changed their flag or particle, only the links and missing faces
    of the cells next to them are made again (kernels.coupling.drop_links, add_links): the
    same links in the same groups (fluid cell, particle; directions in order), in the same
    order (that of the fluid cells), and the same missing faces as a build of all of them
    from the surface cells, in a 30% suspension of
    settling spheres (each step that updated them compared, and the fluid cells that hold
    the links of two particles)."""
    from parlbm.bench import _coupled_scene
    from parlbm.runner import Run

    run = Run(_coupled_scene(0.3, "float64"), MPI.COMM_SELF, None, progress=False)
    cp = next(ph for ph in run.phases if ph.name == "coupling").cp
    run.run(256)  # the grains settle: their cells change at most steps from step ~260
    compared = 0
    for _ in range(12):
        u0 = cp.links_updated
        run.run(1)
        if cp.links_updated == u0:
            continue
        got = _link_groups(cp)
        arrays = cp.link_x[:cp.n_links].copy(), cp.link_q[:cp.n_links].copy()
        cp._update_links((cp.surf[:cp.n_surf],), all_links=True)
        built = _link_groups(cp)
        assert built == got
        # in the same order too: that of the fluid cells
        assert np.array_equal(cp.link_x[:cp.n_links], arrays[0]) and np.array_equal(cp.link_q[:cp.n_links], arrays[1])
        assert np.all(np.diff(arrays[0]) >= 0)
        compared += 1
    assert compared >= 2
    xs = [x for x, _ in built[0]]
    assert len(xs) > len(set(xs))  # fluid cells between two grains: links to both
