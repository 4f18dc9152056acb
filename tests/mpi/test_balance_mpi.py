"""The load balancer on 2 and 3 ranks: the imbalance column, re-splits that change nothing
in the physics, nothing lost at moving bounds.

Run: NUMBA_NUM_THREADS=1 MPIEXEC_TIMEOUT=300 timeout 600 mpiexec -n 2 python -m pytest --with-mpi tests/mpi/test_balance_mpi.py
(the imbalance tests need 2 ranks, the dam break with re-splits 3; the others run on any).
"""
import os

import numpy as np
import pytest
from mpi4py import MPI

from parlbm.runner import Run
from parlbm.scene import load_scene

pytestmark = [pytest.mark.mpi(min_size=2), pytest.mark.timeout(600)]
WORLD = MPI.COMM_WORLD
SCENES = os.path.join(os.path.dirname(os.path.dirname(__file__)), "scenes")

# A static pool behind a wall in the low half of a closed box: with 2 slabs along x all the
# liquid is on rank 0, rank 1 holds gas only. Free-slip faces: their links are visited only
# for wetted cells, so the gas rank has no wall work (the no-slip wall slots of dry cells are
# filled every step, see the report of test_imbalance_all_liquid_on_one_rank).
POOL = """
name = "pool"
[domain]
size = [0.128, 0.016, 0.064]
dx = 0.001
periodic = [false, false, false]
gravity = [0.0, 0.0, -9.81]
[time]
end = 1.0
dt = 5.0e-5
[fluid]
density = 1000.0
viscosity = 0.2
collision = "trt"
[[fluid.fill]]
shape = "box"
min = [0.0, 0.0, 0.0]
max = [{xmax}, 0.016, {zmax}]
{wall}
[boundary]
x_min = "free_slip"
x_max = "free_slip"
y_min = "free_slip"
y_max = "free_slip"
z_min = "free_slip"
z_max = "free_slip"
[output]
every = 1.0
fields = ["fill"]
"""
WALL = """[[obstacle]]
name = "wall"
shape = "box"
min = [0.060, 0.0, 0.0]
max = [0.064, 0.016, 0.064]"""


def scene_file(tmp_path, text, name="scene.toml"):
    path = tmp_path / f"{name}.{WORLD.rank}.toml"
    path.write_text(text)
    return load_scene(str(path))


def measured_imbalance(scene, steps=400):
    """The imbalance column of a series row over `steps` steps after a warm-up."""
    run = Run(scene, WORLD, None, progress=False)
    run.run(20)  # kernels loaded, first conversions done
    run.diagnostics()  # the row's interval starts here
    run.run(steps)
    return run.diagnostics()["imbalance"]


@pytest.mark.mpi(min_size=2)
@pytest.mark.skipif(WORLD.size != 2, reason="two slabs: run on 2 ranks")
def test_imbalance_all_liquid_on_one_rank(tmp_path):
    """All the liquid on rank 0: measured 1.57-1.71 on the 2-core VM (shared with other jobs) (rank 0 1.9 ms of work per
    step, rank 1 0.4 ms). Not 2 because gas cells are not free: the stability check takes
    the moments of the whole block (0.08 ms a step on average), the flag scans of the
    rebuild (0.06), the shell moments of the face layer (0.1) and the launch of kernels on
    empty lists. The time waiting in halo exchanges is left out (it was counted as work and
    the column read 1.00)."""
    imb = measured_imbalance(scene_file(tmp_path, POOL.format(xmax=0.060, zmax=0.060, wall=WALL)))
    if WORLD.rank == 0:
        print(f"imbalance, all liquid on rank 0: {imb:.3f}")
    assert 1.4 < imb < 2.0


@pytest.mark.mpi(min_size=2)
@pytest.mark.skipif(WORLD.size != 2, reason="two slabs: run on 2 ranks")
def test_imbalance_symmetric_scene(tmp_path):
    """A layer of liquid over the whole floor: the same work on both ranks, about 1."""
    imb = measured_imbalance(scene_file(tmp_path, POOL.format(xmax=0.128, zmax=0.030, wall="")))
    if WORLD.rank == 0:
        print(f"imbalance, symmetric: {imb:.3f}")
    assert 0.95 <= imb < 1.2  # measured 1.00-1.07


# ------------------------------------------------------------------ re-splits change nothing

def gathered_state(run):
    """The run's state registry as whole-domain arrays (fields assembled from the blocks,
    particle columns of all ranks sorted by id), the same on every rank."""
    out = {}
    st = run.state()
    for name in sorted(st):
        kind, data = st[name]
        if kind == "field":
            parts = WORLD.allgather((tuple(int(s) for s in run.sub.start), np.asarray(data)))
            shape = tuple(int(n) for n in run.grid.global_shape)
            a = np.zeros(data.shape[:-3] + shape, data.dtype)
            for (i, j, k), f in parts:
                a[..., i:i + f.shape[-3], j:j + f.shape[-2], k:k + f.shape[-1]] = f
            out[name] = a
        elif kind == "particles":
            parts = WORLD.allgather({c: np.asarray(v) for c, v in data.items()})
            cols = {c: np.concatenate([p[c] for p in parts]) for c in parts[0]}
            words = [c[:-3] for c in cols if c.endswith("_hi")]
            if len(cols) == 3 and len(words) == 1:  # one exact integer per rank (phases.int_entry): the total
                from parlbm.phases import int_total

                out[f"{name}/total"] = np.array([str(int_total(cols, words[0]))])
                continue
            order = np.argsort(cols["id"], kind="stable")
            for c, v in cols.items():
                out[f"{name}/{c}"] = v[order]
        else:
            out[name] = np.asarray(data)
    return out


def assembled(run, block):
    """The whole interior field from every rank's block (on every rank)."""
    parts = WORLD.allgather((tuple(int(s) for s in run.sub.start), np.asarray(block)))
    shape = tuple(int(n) for n in run.grid.global_shape)
    out = np.zeros(shape + block.shape[3:], block.dtype)
    for (i, j, k), f in parts:
        out[i:i + f.shape[0], j:j + f.shape[1], k:k + f.shape[2]] = f
    return out


def assert_same_state(a, b, wet=None):
    """Every entry to the bit; the populations only in the liquid cells `wet` (a gas cell's
    slots hold what the neighbouring block's reconstruction left there, which nothing reads:
    a gas cell that turns interface gets new populations)."""
    assert sorted(a) == sorted(b)
    for name in a:
        x, y = a[name], b[name]
        assert x.dtype == y.dtype and x.shape == y.shape, name
        if name == "fluid/f" and wet is not None:
            x, y = x[:, wet], y[:, wet]
        assert np.array_equal(np.ascontiguousarray(x).view(np.uint8), np.ascontiguousarray(y).view(np.uint8)), name


def wet_cells(run):
    flag = assembled(run, run.fields(["flag"])["flag"])
    return (flag == 1) | (flag == 2)


def z_cut_sets(run, narrow):
    """Three sets of whole cuts that move the z bounds of `run` (z slabs) within its z
    capacity: the first block `narrow` planes wide, the last one so, and the equal split."""
    g, p, cap = run.grid.global_shape, run.grid.dims[2], run.grid.z_capacity
    n = g[2]
    rest = np.linspace(narrow, n, p).round().astype(int).tolist()  # the other blocks share the rest
    low = [0] + rest
    high = [n - c for c in reversed(low)]  # the mirror image
    out = [((0, g[0]), (0, g[1]), tuple(c)) for c in (low, high, run.grid.cuts[2])]
    for c in out:
        assert all(narrow <= b - a <= cap for a, b in zip(c[2], c[2][1:])), c
    # and, where the others keep 4 planes each (3 ranks), the first block as wide as the
    # capacity: its populations fill their copy stride (no plane to spare) and still sit at
    # the offset of its first plane in their buffer (parlbm.fluid.Fluid.z_offset)
    if p > 2 and n - cap >= 4 * (p - 1):
        full = [0] + np.linspace(cap, n, p).round().astype(int).tolist()
        assert all(4 <= b - a <= cap for a, b in zip(full, full[1:])) and full[1] - full[0] == cap, full
        out.append(((0, g[0]), (0, g[1]), tuple(full)))
    return out


def cycling(sets):
    """A `propose` for Balancer: the cut sets in turn (whole cuts per axis)."""
    state = {"i": 0}

    def propose(step, bal):
        c = sets[state["i"] % len(sets)]
        state["i"] += 1
        return c

    return propose


def x_cuts(run, xs):
    g = run.grid.global_shape
    return [(tuple(x), (0, g[1]), (0, g[2])) for x in xs]


def check_ids_every_step(run, extra=None):
    """After every step of `run`: each particle id on exactly one rank (then `extra(sim)`).
    Returns the list of the steps checked."""
    from parlbm.simulation import Schedule

    total = run.granular.n_global
    seen = []

    def check(sim):
        s = run.granular.store
        ids = np.concatenate(WORLD.allgather(s.id[:s.n].copy()))
        assert len(ids) == total and len(np.unique(ids)) == total, f"step {sim.step}"
        if extra is not None:
            extra(sim)
        seen.append(sim.step)

    run.sim.add_callback(Schedule.every_steps(1), check)
    return seen


@pytest.mark.mpi(min_size=3)
@pytest.mark.skipif(WORLD.size != 3, reason="cut sets for 3 ranks: run on 3 ranks")
def test_resplits_change_nothing_in_a_dam_break():
    """Dam break on 3 ranks, re-split every 25 steps through three cut sets (block shapes
    whose kernels the other tests compile too): state and snapshot fields to the bit of the
    run without re-splits."""
    from parlbm.balancer import Balancer

    sc = load_scene(os.path.join(SCENES, "dambreak_small.toml"))
    steps = 300
    ref = Run(sc, WORLD, None, progress=False)
    ref.run(steps)
    run = Run(sc, WORLD, None, progress=False)
    sets = x_cuts(run, [(0, 12, 38, 64), (0, 26, 52, 64), (0, 22, 43, 64)])
    bal = Balancer(run, every=25, force=True, propose=cycling(sets), log=False).attach()
    run.run(steps)
    assert run.rebalance_count == steps // 25  # every check moves the bounds (the last back to equal)
    assert_same_state(gathered_state(ref), gathered_state(run), wet_cells(ref))
    for name in ("fill", "flag", "velocity", "density", "pressure"):
        assert np.array_equal(assembled(run, run.fields([name])[name]), assembled(ref, ref.fields([name])[name])), name
    a, b = ref.diagnostics(), run.diagnostics()
    for col in ("fluid_mass", "kinetic_energy", "max_velocity", "front_position_x", "boundary_mass_in"):
        assert a[col] == b[col], col
    assert len(bal.history) == run.rebalance_count


def z_planes(planes, per_rank):
    """The scene's z planes, or more on many ranks: z slabs need 8 planes a rank
    (balancer.grid_for) and the cut sets `per_rank` (> 8) on average."""
    return max(planes, per_rank * WORLD.size)


@pytest.mark.mpi(min_size=2)
def test_z_resplits_compile_nothing_and_change_nothing():
    """With parallel.balance the "auto" grid is z slabs whose populations are allocated at a
    z capacity (balancer.grid_for): re-splits every 20 steps through three sets of z cuts keep
    the compiled stream-collide kernels (the same objects: no layout is new) and give the
    state and fields of the run without balancing (x slabs) to the bit."""
    from parlbm.balancer import Balancer

    path = os.path.join(SCENES, "dambreak_small.toml")
    nz = z_planes(32, 8)  # the scene's 32 planes up to 4 ranks (more gas above on more)
    tall = [f"domain.size=[0.064, 0.008, {nz / 1000}]"]
    steps = 200
    ref = Run(load_scene(path, tall), WORLD, None, progress=False)
    ref.run(steps)
    run = Run(load_scene(path, tall + ["parallel.balance={every=20, threshold=1.000001}"]), WORLD, None,
              progress=False)
    p = WORLD.size
    assert run.grid.dims == (1, 1, p) and run.grid.z_capacity == min(nz, -(-2 * nz // p))
    sets = z_cut_sets(run, 6)
    kernels = run.fluid.kernels
    bal = Balancer(run, every=20, force=True, propose=cycling(sets), log=False).attach()
    run.run(steps)
    assert run.rebalance_count == steps // 20  # every check moves the z cuts
    assert run.fluid.kernels is kernels
    assert_same_state(gathered_state(ref), gathered_state(run), wet_cells(ref))
    for name in ("fill", "flag", "velocity", "density", "pressure"):
        assert np.array_equal(assembled(run, run.fields([name])[name]), assembled(ref, ref.fields([name])[name])), name
    assert len(bal.history) == run.rebalance_count


@pytest.mark.mpi(min_size=2)
def test_z_resplits_change_nothing_with_an_inflow():
    """The dam break of the z re-split test fed through an inflow face at x_min (a re-split
    builds the phases without the initial fill and populations, phases.build): re-splits
    every 20 steps give the state, fields and inflow books of the run without balancing to
    the bit."""
    from parlbm.balancer import Balancer

    path = os.path.join(SCENES, "dambreak_small.toml")
    more = [f"domain.size=[0.064, 0.008, {z_planes(32, 8) / 1000}]",
            'boundary.x_min={type="velocity", value=[0.05, 0.0, 0.0]}']
    steps = 160
    ref = Run(load_scene(path, more), WORLD, None, progress=False)
    ref.run(steps)
    run = Run(load_scene(path, more + ["parallel.balance={every=20, threshold=1.000001}"]), WORLD, None,
              progress=False)
    sets = z_cut_sets(run, 6)
    Balancer(run, every=20, force=True, propose=cycling(sets), log=False).attach()
    run.run(steps)
    assert run.rebalance_count == steps // 20
    assert_same_state(gathered_state(ref), gathered_state(run), wet_cells(ref))
    for name in ("fill", "flag", "velocity", "pressure"):
        assert np.array_equal(assembled(run, run.fields([name])[name]), assembled(ref, ref.fields([name])[name])), name
    a, b = ref.diagnostics(), run.diagnostics()
    assert a["boundary_mass_in"] > 0
    for col in ("fluid_mass", "boundary_mass_in", "kinetic_energy"):
        assert a[col] == b[col], col


@pytest.mark.mpi(min_size=2)
def test_z_resplits_change_nothing_with_grains_through_a_surface():
    """Spheres and clumps falling through the surface of a Bingham pool (the scene of
    tests/mpi/test_coupling_fs_mpi.py, 36 cells tall here), balanced on z slabs and re-split
    every 25 steps through three sets of z cuts while grains straddle them: after every step
    each particle id is on exactly one rank; state, fields and particles are those of the run
    without balancing (x slabs) to the bit."""
    from parlbm.balancer import Balancer

    path = os.path.join(SCENES, "coupling_free_surface.toml")
    tall = [f"domain.size=[0.036, 0.012, {z_planes(36, 9) / 1000}]"]  # 36 planes up to 4 ranks
    steps = 200
    ref = Run(load_scene(path, tall), WORLD, None, progress=False)
    ref.run(steps)
    run = Run(load_scene(path, tall + ["parallel.balance={every=25, threshold=1.000001}"]), WORLD, None,
              progress=False)
    p = WORLD.size
    assert run.grid.dims == (1, 1, p)
    sets = z_cut_sets(run, 8)  # 8 planes: the coupling's ghost range for grains of 3 cells
    bal = Balancer(run, every=25, force=True, propose=cycling(sets), log=False).attach()
    seen = check_ids_every_step(run)
    run.run(steps)
    assert len(seen) == steps and run.rebalance_count == steps // 25 == len(bal.history)
    assert_same_state(gathered_state(ref), gathered_state(run), wet_cells(ref))
    for name in ("fill", "flag", "velocity", "pressure"):
        assert np.array_equal(assembled(run, run.fields([name])[name]), assembled(ref, ref.fields([name])[name])), name


@pytest.mark.mpi(min_size=2)
def test_resplit_keeps_the_fluid_mass():
    """A re-split to very uneven blocks and back: the liquid mass to the bit."""
    sc = load_scene(os.path.join(SCENES, "dambreak_small.toml"))
    run = Run(sc, WORLD, None, progress=False)
    run.run(40)
    m0 = run.liquid_mass()
    n = run.grid.global_shape[0]
    p = WORLD.size
    first = [0] + [n - 8 * (p - r) for r in range(1, p)] + [n]  # the last blocks 8 planes wide
    run.resplit((tuple(first), run.grid.cuts[1], run.grid.cuts[2]))
    assert run.liquid_mass() == m0
    assert run.grid.cuts[0] == tuple(first)
    run.resplit(tuple(tuple(c) for c in Run(sc, WORLD, None, progress=False).grid.cuts))
    assert run.liquid_mass() == m0


@pytest.mark.mpi(min_size=2)
def test_resplits_keep_every_clump_once():
    """Tetrahedral clumps falling in a box periodic in x and y, re-split every 10 steps
    between uneven slabs while clumps straddle the bounds (in the ghost layers): after every
    step each id is owned by exactly one rank; the particle state is the run's without
    re-splits to the bit."""
    from parlbm.balancer import Balancer
    from test_dem_scenes import clump_bed

    sc = clump_bed(grid=[WORLD.size, 1, 1])
    steps = 120
    ref = Run(sc, WORLD, None, progress=False)
    ref.run(steps)
    run = Run(sc, WORLD, None, progress=False)
    n = run.grid.global_shape[0]
    p = WORLD.size
    low = [0] + [4 * r for r in range(1, p)] + [n]              # narrow low blocks
    high = [0] + [n - 4 * (p - r) for r in range(1, p)] + [n]   # narrow high blocks
    mid = list(run.grid.cuts[0])
    sets = x_cuts(run, [low, high, mid])
    bal = Balancer(run, every=10, force=True, propose=cycling(sets), log=False).attach()

    def inside(sim):  # the owner holds the centre: positions inside its block (or just moved out)
        s = run.granular.store
        x = s.x[:s.n, 0] / sc.domain.dx
        lo, hi = run.grid.extent()[0]
        assert np.all((x >= lo - 0.1) & (x <= hi + 0.1)), f"step {sim.step}"

    seen = check_ids_every_step(run, inside)
    run.run(steps)
    assert len(seen) == steps and run.rebalance_count == steps // 10
    assert len(bal.history) == run.rebalance_count
    a, b = gathered_state(ref), gathered_state(run)
    assert_same_state(a, b)
