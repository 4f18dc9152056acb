"""Uneven blocks (explicit cuts of the process grid, as a load balancer sets them): the fluid,
the free surface and the DEM give the same bits as on one rank, with the halo exchange, the
links, the particle migration and the output all on the uneven extents.

Run: mpiexec -n 3 python -m pytest --with-mpi tests/mpi/test_cuts_mpi.py
"""
import os
import time

import numpy as np
import pytest
from mpi4py import MPI

from parlbm.dem import Granular
from parlbm.runner import Run
from parlbm.scene import load_scene
from decomposition.cartesian import ProcessGrid
from test_dem_scenes import bed

pytestmark = [pytest.mark.mpi(min_size=2), pytest.mark.timeout(300)]
WORLD = MPI.COMM_WORLD
SCENES = os.path.join(os.path.dirname(os.path.dirname(__file__)), "scenes")


def uneven(n, p):
    """Cuts that give the first block about a fifth of the cells and split the rest equally."""
    first = max(1, n // 5)
    rest = [first + (n - first) * r // (p - 1) for r in range(p)] if p > 1 else []
    return tuple([0] + rest) if p > 1 else (0, n)


def gathered(run, field):
    """The whole interior field on every rank, from each rank's block at its extent."""
    parts = WORLD.allgather((tuple(int(s) for s in run.sub.start), field))
    shape = tuple(int(n) for n in run.grid.global_shape)
    out = np.zeros(shape + field.shape[3:], dtype=field.dtype)
    for (i, j, k), f in parts:
        out[i:i + f.shape[0], j:j + f.shape[1], k:k + f.shape[2]] = f
    return out


@pytest.mark.parametrize("scene,steps", [("invariance.toml", 120), ("dambreak_small.toml", 300)])
def test_fluid_and_free_surface_on_uneven_blocks(scene, steps):
    sc = load_scene(os.path.join(SCENES, scene))
    ref = Run(sc, MPI.COMM_SELF, None, progress=False)
    ref.run(steps)
    n = ref.grid.global_shape[0]
    cuts = (uneven(n, WORLD.size), (0, ref.grid.global_shape[1]), (0, ref.grid.global_shape[2]))
    run = Run(sc, WORLD, None, progress=False, cuts=cuts)
    assert run.grid.extent()[0] == cuts[0][run.grid.coords[0]:run.grid.coords[0] + 2]
    assert len({int(w) for w in run.grid.block_widths(0)}) > 1  # the blocks differ in size
    run.run(steps)
    want, got = ref.fields(), run.fields()
    for name in ("fill", "flag", "velocity", "density"):
        assert np.array_equal(gathered(run, got[name]), want[name]), name
    a, b = ref.diagnostics(), run.diagnostics()
    for col in ("fluid_mass", "kinetic_energy", "max_velocity", "front_position_x"):
        assert a[col] == b[col], col


def test_dem_on_uneven_blocks():
    """The settling bed on uneven slabs along x: positions and velocities to the bit."""
    steps = 600
    ref = None
    if WORLD.rank == 0:
        g1 = Granular(bed(), MPI.COMM_SELF)
        g1.run(steps)
        o = np.argsort(g1.store.id[:g1.store.n])
        ref = (g1.store.x[:g1.store.n][o], g1.store.v[:g1.store.n][o])
    req = WORLD.Ibarrier()
    while not req.Test():
        time.sleep(0.02)
    ref = WORLD.bcast(ref, root=0)
    sc = bed(grid=[WORLD.size, 1, 1])
    probe = Granular(bed(), MPI.COMM_SELF)
    shape = probe.grid.global_shape
    grid = ProcessGrid(WORLD, shape, sc.domain.periodic, [WORLD.size, 1, 1],
                       (uneven(shape[0], WORLD.size), (0, shape[1]), (0, shape[2])))
    g = Granular(sc, WORLD, grid)
    g.run(steps)
    s = g.store
    parts = WORLD.allgather((s.id[:s.n].copy(), s.x[:s.n].copy(), s.v[:s.n].copy()))
    ids = np.concatenate([p[0] for p in parts])
    o = np.argsort(ids)
    assert np.array_equal(ids[o], np.arange(len(ids)))
    assert np.array_equal(np.concatenate([p[1] for p in parts])[o], ref[0])
    assert np.array_equal(np.concatenate([p[2] for p in parts])[o], ref[1])


def test_new_interface_cells_beside_z_cuts(monkeypatch):
    """The bench's dam break (192 x 8 x 61 cells) on z slabs, as the load balancer cuts it:
    the column falls through the cuts and the surge runs up the far wall, so new interface
    cells appear beside a cut and take the mean of their liquid neighbours, ghosts included
    (the moments of freesurface.SourceMoments, sent for those cells only). The same bits as
    on one rank, and the exchange carried moments."""
    import parlbm.freesurface as fsmod
    from parlbm.bench import _dambreak_scene

    sent = [0]
    pack = fsmod.SourceMoments.pack

    def counted(self, F, base):
        pack(self, F, base)
        sent[0] += sum(self._counts) // 5

    steps = 400
    ref = Run(_dambreak_scene(48, "float64"), MPI.COMM_SELF, None, progress=False)
    ref.run(steps)
    g = ref.grid.global_shape
    monkeypatch.setattr(fsmod.SourceMoments, "pack", counted)
    sc = _dambreak_scene(48, "float64", [f"parallel.grid=[1, 1, {WORLD.size}]"])
    run = Run(sc, WORLD, None, progress=False, cuts=((0, g[0]), (0, g[1]), uneven(g[2], WORLD.size)))
    run.run(steps)
    want, got = ref.fields(), run.fields()
    for name in ("fill", "flag", "velocity", "density"):
        assert np.array_equal(gathered(run, got[name]), want[name]), name
    assert ref.diagnostics()["fluid_mass"] == run.diagnostics()["fluid_mass"]
    assert WORLD.allreduce(sent[0]) > 20  # new interface cells took ghosts' moments
