"""Fluid core against analytical solutions (lattice units unless stated).

Poiseuille: u(z) = g (h^2/4 - z^2) / (2 nu) with half-way bounce-back walls at the faces.
TRT with Lambda = 3/16 puts the bounce-back wall exactly half-way, so its Poiseuille profile is
exact to round-off; the second-order convergence is shown with Lambda = 1/4, whose wall
location error scales as 1/H^2.
"""
import math

import numpy as np
import pytest
from mpi4py import MPI

from parlbm.runner import Run
from parlbm.scene import scene_from_dict
from fluidcases import channel

COMM = MPI.COMM_SELF


def steady_profile(d, steps):
    run = Run(scene_from_dict(d), COMM, None, progress=False)
    run.run(steps)
    rho, u = run.fluid.moments()
    return run, rho, u


def poiseuille_error(H, magic=None, collision="trt", tau=1.0):
    g = 1e-6
    nu = (tau - 0.5) / 3
    steps = int(2.5 * H * H / nu)
    run, rho, u = steady_profile(channel(H=H, tau=tau, collision=collision, magic=magic, g_lat=g), steps)
    z = np.arange(H) + 0.5 - H / 2
    exact = g / (2 * nu) * ((H / 2) ** 2 - z**2)
    num = u[0, 0, :, 0]
    return np.linalg.norm(num - exact) / np.linalg.norm(exact)


def test_poiseuille_trt_16_cells():
    err = poiseuille_error(16)
    assert err <= 0.01
    assert err < 1e-9  # Lambda = 3/16: exact up to round-off and the steady-state residual


def test_poiseuille_second_order():
    errs = [poiseuille_error(H, magic=0.25) for H in (8, 16, 32)]
    ratios = [errs[i] / errs[i + 1] for i in range(2)]
    assert errs[1] <= 0.01
    assert min(ratios) >= 3.5, (errs, ratios)


def test_poiseuille_bgk_16_cells():
    assert poiseuille_error(16, collision="bgk", tau=0.8) <= 0.01


def test_couette_exact():
    H, uw, tau = 16, 0.01, 1.0
    nu = (tau - 0.5) / 3
    steps = int(math.log(1e13) * H * H / (nu * math.pi**2)) + 200
    run, rho, u = steady_profile(channel(H=H, tau=tau, g_lat=0.0, wall_velocity=uw), steps)
    exact = uw * (np.arange(H) + 0.5) / H
    assert np.abs(u[:, :, :, 0] - exact).max() < 1e-10
    assert np.abs(u[..., 1:]).max() < 1e-12


def test_taylor_green_decay_rate():
    L, U0, tau = 32, 0.02, 0.6
    nu = (tau - 0.5) / 3
    dx = dt = 1.0  # SI = lattice for this test
    d = {
        "name": "tgv",
        "domain": {"size": [L, L, 2], "dx": dx, "periodic": [True, True, True], "gravity": [0, 0, 0]},
        "time": {"end": 1e9, "dt": dt, "characteristic_velocity": U0},
        "fluid": {"density": 1.0, "rheology": "newtonian", "viscosity": nu, "collision": "trt"},
        "output": {"every": 1e9, "fields": ["velocity"]},
    }
    run = Run(scene_from_dict(d), COMM, None, progress=False)
    k = 2 * math.pi / L
    ix = run.sub.global_indices(wrapped=True)
    X, Y = np.meshgrid((ix[0] + 0.5) * k, (ix[1] + 0.5) * k, indexing="ij")
    shape = run.sub.ghosted_shape
    u = np.zeros(shape + (3,))
    u[..., 0] = (U0 * np.sin(X) * np.cos(Y))[:, :, None]
    u[..., 1] = (-U0 * np.cos(X) * np.sin(Y))[:, :, None]
    rho = np.ones(shape) + (3 * (-U0**2 / 4) * (np.cos(2 * X) + np.cos(2 * Y)))[:, :, None]
    run.fluid.initialise(rho, u)
    amps = []
    t_sample = [200, 600]
    run.run(t_sample[0])
    amps.append(np.sqrt((run.fluid.moments()[1] ** 2).sum()))
    run.run(t_sample[1] - t_sample[0])
    amps.append(np.sqrt((run.fluid.moments()[1] ** 2).sum()))
    rate = math.log(amps[0] / amps[1]) / (t_sample[1] - t_sample[0])
    exact = 2 * nu * k * k
    assert abs(rate / exact - 1) < 0.01, (rate, exact)


def test_hydrostatic_column():
    """Closed box under gravity at rest: p(top) - p(z) = rho g (z_top - z) within 0.5%."""
    H = 40
    d = channel(H=H, tau=0.8, g_lat=0.0)
    d["domain"]["periodic"] = [True, True, False]
    g_si = 9.81
    d["domain"]["gravity"] = [0.0, 0.0, -g_si]
    d["time"]["dt"] = 5e-5  # g_lat = 2.45e-5: density varies by 3 g H = 0.3% (weak compressibility)
    d["fluid"]["viscosity"] = 1000.0 * (0.7 / 3) * 1e-6 / 5e-5  # tau = 1.2: damps the acoustic modes
    run, rho, u = steady_profile(d, 4000)
    p_si = run.units.pressure_si(rho[0, 0, :])
    z = (np.arange(H) + 0.5) * run.units.dx
    dp = p_si - p_si[-1]
    rho_mean = run.units.density_si(rho[0, 0, :]).mean()
    exact = rho_mean * g_si * (z[-1] - z)
    assert np.abs(dp[:-1] / exact[:-1] - 1).max() < 0.005
    assert np.abs(u).max() < 1e-6  # lattice units: at rest


def random_populations(G, seed):
    """Both population copies of G cells near rest, perturbed."""
    return 1.0 / 19 + 1e-3 * np.random.default_rng(seed).standard_normal(2 * 19 * G)


def two_runs_per_row(shape, runs):
    """(run_start, run_len) of two runs in each interior row (j, k) of a ghosted block of
    `shape`: runs(j, k) gives their (first i, length)."""
    starts, lens = [], []
    for k in range(1, shape[2] - 1):
        for j in range(1, shape[1] - 1):
            row = shape[0] * (j + shape[1] * k)
            for i, n in runs(j, k):
                starts.append(row + i)
                lens.append(n)
    return np.array(starts, dtype=np.int64), np.array(lens, dtype=np.int64)


@pytest.mark.parametrize("rheology", [None, "bingham"])
def test_prefetching_kernels_give_the_same_bits(rheology):
    """The stream-collide kernels with the next-run prefetch (blocks beyond the last-level
    cache: codegen.wants_prefetch) write the same bits as those without, on runs of cells
    separated by gaps (where the prefetch acts)."""
    from parlbm.kernels import codegen
    from parlbm.kernels.codegen import stream_collide_kernels
    from parlbm.kernels.codegen_rheology import rheology_kernels
    from parlbm.boundaries import run_chunks
    from parlbm.rheology import Rheology

    shape = (40, 9, 8)
    G = int(np.prod(shape))
    F = random_populations(G, 3)
    # two runs per row, 12 cells apart
    run_start, run_len = two_runs_per_row(shape, lambda j, k: ((1, 7), (20, 1 + (j + k) % 18)))
    chunk = run_chunks(run_len, 4)
    out = []
    for prefetch in (False, True):
        Fp = F.copy()
        if rheology is None:
            k = stream_collide_kernels(codegen.layout(shape), prefetch)[0]
            k(Fp, run_start, run_len, chunk, np.zeros(4, np.int64), 1.0 / 0.8, 1.0 / 0.6, 0.0, 0.0, -1e-5)
        else:
            rh = Rheology(model=rheology, tau0=0.8, tau_y=2e-5)
            k = rheology_kernels(codegen.layout(shape), rh, prefetch)[0]
            tau = np.full(G, 0.8)
            k(Fp, run_start, run_len, chunk, np.zeros(4, np.int64), tau, np.zeros(chunk.size, dtype=np.int64), rh.params(), 0.0, 0.0, -1e-5)
        out.append(Fp)
    assert "prefetch_read(F" in codegen.module_source(codegen.layout(shape), True)
    assert "prefetch_read(F" not in codegen.module_source(codegen.layout(shape), False)
    assert not np.array_equal(out[0], F)
    assert np.array_equal(out[0], out[1])


def test_vector_runs_cover_the_same_cells_and_give_the_same_bits():
    """kernels.boundary.vector_runs ends a run of a length not a multiple of the vector width
    with an overlapping piece of that width: the pieces cover each run's cells and no other,
    each is a multiple of the width or a whole run no longer than it, and the constant-tau
    kernel writes the same bits over them as over the runs (with periodic images: wrap)."""
    from parlbm.boundaries import run_chunks
    from parlbm.kernels import codegen
    from parlbm.kernels.boundary import vector_runs
    from parlbm.kernels.codegen import stream_collide_kernels

    shape = (40, 9, 8)
    G = int(np.prod(shape))
    F = random_populations(G, 5)
    # runs of 1 to 19 cells, then the rest of the row
    run_start, run_len = two_runs_per_row(
        shape, lambda j, k: ((1, 1 + (j + 2 * k) % 19), (3 + (j + 2 * k) % 19, shape[0] - 5 - (j + 2 * k) % 19)))
    width = 4
    out_s, out_l = np.zeros(2 * len(run_len), np.int64), np.zeros(2 * len(run_len), np.int64)
    m = vector_runs(run_start, run_len, len(run_len), width, out_s, out_l)
    out_s, out_l = out_s[:m], out_l[:m]
    assert m > len(run_len)
    assert np.all((out_l % width == 0) | (out_l <= width))
    cover = lambda s, l: np.unique(np.concatenate([np.arange(a, a + b) for a, b in zip(s, l)]))  # noqa: E731
    assert np.array_equal(cover(out_s, out_l), cover(run_start, run_len))
    assert int(out_l.sum()) > int(run_len.sum())  # overlaps
    k = stream_collide_kernels(codegen.layout(shape), False)[0]
    res = []
    for s, l in ((run_start, run_len), (out_s, out_l)):
        Fp = F.copy()
        k(Fp, s, l, run_chunks(l, 4), np.array([1, 1, 0, shape[2]], np.int64), 1.0 / 0.8, 1.0 / 0.6, 0.0, 0.0,
          -1e-5)
        res.append(Fp)
    assert not np.array_equal(res[0], F)
    assert np.array_equal(res[0], res[1])


@pytest.mark.parametrize("rheology", [None, "bingham"])
def test_kernel_periodic_images_equal_the_halo_copies(rheology):
    """A fluid-only run on one block lets the stream-collide kernels write the periodic images
    (Fluid.kernel_wrap, codegen.wrap_lines) instead of the halo exchange's copies: the same
    bits after 60 steps, on a box periodic in x and y with walls in z, an obstacle on the
    periodic seam and a forced flow (runs of every length, edges and corners crossed)."""
    from parlbm.fluid import NO_WRAP

    n = 12
    d = {"name": "wrap", "domain": {"size": [n, n - 2, 7], "dx": 1.0, "periodic": [True, True, False],
                                     "gravity": [2e-5, 1e-5, 0.0]},
         "time": {"end": 1e9, "dt": 1.0, "characteristic_velocity": 0.05},
         "fluid": {"density": 1.0, "viscosity": 0.1, "collision": "trt"},
         "boundary": {"z_max": {"type": "velocity", "value": [0.01, 0.02, 0.0]}},
         "obstacle": [{"name": "ball", "shape": "sphere", "center": [0.5, 4.0, 3.0], "radius": 2.2}],
         "output": {"every": 1e9, "fields": ["velocity"]}}
    if rheology:
        d["fluid"] = {"density": 1.0, "rheology": "bingham", "plastic_viscosity": 0.1, "yield_stress": 1e-6}
    runs = []
    for wrap in (True, False):
        run = Run(scene_from_dict(d), COMM, None, progress=False)
        assert list(run.fluid.wrap[:3]) == [1, 1, 0]
        if not wrap:
            run.fluid.wrap = NO_WRAP
        run.run(60)
        runs.append(run)
    a, b = (r.fluid for r in runs)
    assert a.parity == b.parity
    # the current copy on every fluid cell and every ghost image of one (the solid slots
    # hold the wall links' values in both)
    from parlbm import flags

    fluid = a.flag == flags.FLUID
    assert np.array_equal(a.flag, b.flag) and fluid[0].any() and fluid[:, 0].any()
    assert np.array_equal(a.copy(a.parity)[:, fluid], b.copy(b.parity)[:, fluid])
    rho_a, u_a = a.moments()
    rho_b, u_b = b.moments()
    assert np.array_equal(rho_a, rho_b) and np.array_equal(u_a, u_b)
    assert np.abs(u_a).max() > 1e-4  # it flows
    # every slot the next stream-collide reads is the same: run one more step on both
    for r in runs:
        r.run(1)
    assert all(np.array_equal(x, y) for x, y in zip(a.moments(), b.moments()))
