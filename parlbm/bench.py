"""`parlbm bench`: memory bandwidth, then MLUPS of the real solver time loop.

Cases: a periodic box (fp64 and fp32) and a walled box with obstacles, 1 and all threads,
1 rank and 2 ranks x 1 thread (run under mpiexec as a worker), plus a box that is 90%
solid. Roofline: STREAM triad bandwidth / bytes per cell update (19 reads + 19 writes, no
write-allocate counted), so the fraction is an upper bound a cache-friendly kernel can reach.
"""
from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
import time

import numba
import numpy as np

from parlbm.lattice import Q


@numba.njit(parallel=True)
def _triad(a, b, c, s):
    for i in numba.prange(a.shape[0]):
        a[i] = b[i] + s * c[i]


def triad_bandwidth(threads: int, n: int = 1 << 26, reps: int = 8) -> float:
    """Best STREAM-triad bandwidth in GB/s (3 arrays x 8 B per element) with `threads` threads."""
    numba.set_num_threads(threads)
    a = np.zeros(n)
    b = np.ones(n)
    c = np.ones(n)
    _triad(a, b, c, 3.0)
    best = 0.0
    for _ in range(reps):
        t = time.perf_counter()
        _triad(a, b, c, 3.0)
        best = max(best, 3 * 8 * n / (time.perf_counter() - t) / 1e9)
    return best


def scene_dict(case: str, n: int, precision: str) -> dict:
    """Benchmark scenes in lattice-like SI units (dx = 1 m, dt = 1 s)."""
    d = {
        "name": f"bench_{case}",
        "domain": {"size": [n, n, n], "dx": 1.0, "periodic": [True, True, True], "gravity": [0, 0, 0]},
        "time": {"end": 1e9, "dt": 1.0, "characteristic_velocity": 0.05},
        "fluid": {"density": 1.0, "rheology": "newtonian", "viscosity": 0.1, "collision": "trt"},
        "output": {"every": 1e9, "fields": ["velocity"]},
        "numerics": {"precision": precision},
    }
    if case in ("walled", "solid90"):
        d["domain"]["periodic"] = [False, False, False]
        d["domain"]["gravity"] = [1e-6, 0.0, 0.0]
        d["boundary"] = {"z_max": {"type": "velocity", "value": [0.02, 0.0, 0.0]}}
    if case == "walled":
        d["obstacle"] = [
            {"name": "block", "shape": "box", "min": [n * 0.3, 0, 0], "max": [n * 0.4, n * 0.5, n * 0.3]},
            {"name": "pillar", "shape": "cylinder", "base": [n * 0.7, n * 0.5, 0], "axis": "z",
             "radius": n * 0.1, "height": n * 0.6},
            {"name": "ball", "shape": "sphere", "center": [n * 0.5, n * 0.5, n * 0.7], "radius": n * 0.12},
        ]
    if case == "solid90":
        # A solid block filling 90% of the box: fluid only in a 10% slab at the top.
        d["obstacle"] = [{"name": "fill", "shape": "box", "min": [0, 0, 0], "max": [n, n, n * 0.9]}]
    return d


def _dambreak3d_scene(n: int, precision: str, full: bool = False, viscosity: float = 0.5, bingham: bool = False):
    """A 3-D dam break in a closed tank (walls on every face): n x n/4 x n/2 cells, water
    column of a quarter of the length, full width and 3/4 of the height. `full`: the same
    tank filled with water (a fluid-only run: the fluid kernel on the dam break's tank)."""
    from parlbm.scene import scene_from_dict

    dx = 1.0 / n
    top = [n * dx, n / 4 * dx, n / 2 * dx] if full else [n / 4 * dx, n / 4 * dx, 3 * n / 8 * dx]
    d = {"name": "bench_dambreak3d",
         "domain": {"size": [n * dx, n / 4 * dx, n / 2 * dx], "dx": dx, "periodic": [False, False, False],
                    "gravity": [0.0, 0.0, -9.81]},
         "time": {"end": 10.0},
         "fluid": {"density": 1000.0, "rheology": "newtonian", "viscosity": viscosity, "collision": "trt",
                   "fill": [{"shape": "box", "min": [0, 0, 0], "max": top}]},
         "output": {"every": 10.0, "fields": ["velocity"]},
         "numerics": {"precision": precision}}
    if bingham:  # the same viscosity as the plastic one, and a yield stress
        d["fluid"].update({"rheology": "bingham", "plastic_viscosity": viscosity, "yield_stress": 5.0})
        del d["fluid"]["viscosity"]
    return scene_from_dict(d)


def _dambreak_scene(n: int, precision: str, more=()):
    """The dam-break scene (jobs/scenes/dam_break.toml) at dx = 0.5 m / (4 n), 8 cells thick
    (`more`: further overrides)."""
    from parlbm.scene import load_scene

    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "jobs", "scenes", "dam_break.toml")
    dx = 0.5 / (4 * n)  # n = 128: 512 x 8 x 164 cells
    return load_scene(path, [f"domain.dx={dx!r}", f"numerics.precision=\"{precision}\"",
                             f"domain.size=[0.5, {8 * dx!r}, {round(0.16 / dx) * dx!r}]",
                             f"fluid.fill[0].max=[0.0572, {8 * dx!r}, 0.1144]", *more])


def time_case(case: str, n: int, precision: str, steps: int, comm=None) -> dict:
    """MLUPS of Run.run(steps) after a warm-up, counting active (fluid and interface) cells,
    averaged over the measured steps; for dambreak3d_run over the whole dam break (3000 n / 128
    steps, `steps` unused). Collective."""
    from mpi4py import MPI

    from parlbm.runner import Run
    from parlbm.scene import scene_from_dict

    comm = comm or MPI.COMM_WORLD
    if case.startswith("balance"):
        return time_balance(case, n, comm)
    if case == "dambreak":
        scene = _dambreak_scene(n, precision)
    elif case in ("dambreak3d", "tank3d"):
        scene = _dambreak3d_scene(n, precision, full=case == "tank3d")
    elif case == "dambreak3d_run":
        # Below n = 128 the same viscosity gives tau - 1/2 ~ n and the impact blows up (n = 24,
        # 48: tau = 0.5011, 0.5023); keep n = 128's tau (0.506) there.
        scene = _dambreak3d_scene(n, precision, viscosity=0.5 * max(1.0, 128 / n))
    else:
        scene = scene_from_dict(scene_dict(case, n, precision))
    run = Run(scene, comm, None, progress=False)
    if case == "dambreak3d_run":
        # The whole dam break: the column's collapse, the surge along the floor, its impact on
        # the far wall and the splash (3000 steps at n = 128), after 5 steps of warm-up.
        run.run(5)
        total = 3000 * n // 128
        chunk = max(total // 30, 1)
        comm.Barrier()
        updates = 0.0
        t = time.perf_counter()
        for _ in range(total // chunk):
            a0 = comm.allreduce(run._active_cells())
            run.run(chunk)
            updates += 0.5 * (a0 + comm.allreduce(run._active_cells())) * chunk  # trapezoid per chunk
        comm.Barrier()
        el = time.perf_counter() - t
        steps = total // chunk * chunk
        run.active_cells = updates / steps
    else:
        run.run(200 if case.startswith("dambreak") else 3)  # dam break: let the surge develop first
        comm.Barrier()
        active0 = comm.allreduce(run._active_cells())
        # the full step through the solver, and in between (the same minute, the same arrays)
        # the bare stream-collide kernel on the same runs of cells: halves of each, interleaved
        el = bare = 0.0
        for part in (steps // 2, steps - steps // 2):
            t = time.perf_counter()
            run.run(part)
            comm.Barrier()
            el += time.perf_counter() - t
            bare += _bare_kernel_seconds(run, part, comm)
        run.active_cells = (active0 + comm.allreduce(run._active_cells())) / 2
    cells = max(int(run.sub.shape.prod()), 1)
    res = {"case": case, "n": n, "precision": precision, "ranks": comm.Get_size(),
           "threads": numba.get_num_threads(), "steps": steps, "seconds": el,
           "seconds_per_step": el / steps, "active_cells": run.active_cells,
           "mlups": run.active_cells * steps / el / 1e6,
           # every array of the run (Run.memory), per interior cell of this rank's block
           "bytes_per_cell": comm.allreduce(sum(b for _, b in run.memory())) / comm.allreduce(cells)}
    if case != "dambreak3d_run":
        res["bare_kernel_seconds_per_step"] = bare / steps
        res["full_step_vs_bare_kernel"] = bare / el  # > 1 would mean the full step is faster
    return res


BALANCE = "{ every = 100, threshold = 1.15 }"  # the balanced case's parallel.balance (the default threshold)


def balance_setting() -> str:
    """The balanced case's parallel.balance: BALANCE, or `parlbm bench --balance TABLE`
    (passed to the workers as PARLBM_BENCH_BALANCE)."""
    return os.environ.get("PARLBM_BENCH_BALANCE") or BALANCE


def time_balance(case: str, n: int, comm) -> dict:
    """The dam break of case `dambreak` (jobs/scenes/dam_break.toml at dx = 0.5 m / (4 n), 8
    cells thick: 512 x 8 x 164 cells at n = 128), the whole run after its first step, in
    which the surge crosses the tank and hits its far wall: `balance_static` on equal slabs,
    `balance_on` with the load balancer (parallel.balance = BALANCE). Wall seconds, and the
    time-averaged imbalance: the largest rank's work over the mean (the time in exchanges left out, as in series.csv's
    `imbalance`) summed over the run, and the balancer's own average over its checks (the
    first steps after each re-split, which load or compile kernels, left out of both).
    Collective."""
    from parlbm.runner import Run
    from parlbm.simulation import Schedule

    on = case == "balance_on"
    balance = balance_setting()
    run = Run(_dambreak_scene(n, "float64", [f"parallel.balance={balance}"] if on else []), comm, None,
              progress=False)
    bal = None
    if on and comm.Get_size() > 1:
        from parlbm.balancer import Balancer

        bal = Balancer(run, log=False).attach()
    run.run(1)  # the first step loads (or compiles) the kernels of the initial blocks: not timed
    active = [comm.allreduce(run._active_cells())]  # every 100 steps: MLUPS by the trapezoid rule
    run.sim.add_callback(Schedule.every_steps(100), lambda sim: active.append(comm.allreduce(run._active_cells())))
    comm.Barrier()
    t = time.perf_counter()
    run.run(run.units.steps - 1)  # one call: the balancer sees the steps left (its horizon)
    comm.Barrier()
    el = time.perf_counter() - t
    updates = 100 * (sum(active) - 0.5 * (active[0] + active[-1]))
    work = np.array(comm.allgather(run.compute_seconds))
    cells = max(int(run.sub.shape.prod()), 1)
    res = {"case": case, "n": n, "precision": "float64", "ranks": comm.Get_size(),
           "threads": numba.get_num_threads(), "steps": run.sim.step, "seconds": el,
           "seconds_per_step": el / (run.sim.step - 1), "mlups": updates / el / 1e6,
           "bytes_per_cell": comm.allreduce(sum(b for _, b in run.memory())) / comm.allreduce(cells),
           "imbalance": float(work.max() / work.mean())}
    if bal is not None:
        # the re-splits' overhead: their seconds and what the steps after them took beyond
        # the run's other steps (the mean of those; the steps themselves are the run's work)
        excluded = len(bal.history) * run.EXCLUDED_AFTER_RESPLIT
        other = (el - bal.seconds - bal.first_step_seconds) / max(run.sim.step - 1 - excluded, 1)
        excess = bal.first_step_seconds - excluded * other
        res.update({"balance": balance, "rebalance_count": len(bal.history), "resplit_seconds": bal.seconds,
                    "first_step_seconds": bal.first_step_seconds, "first_step_excess_seconds": excess,
                    "resplit_overhead": (bal.seconds + max(excess, 0.0)) / el, "balancer_mean_imbalance": bal.mean_imbalance(),
                    "final_cuts": [list(c) for c in run.grid.cuts]})
    return res


COUPLED_N = 64  # the coupled cases' box (cells per side), whatever --size: d = 12 cells


def _coupled_scene(fraction: float, precision: str):
    """Spheres of 12 cells (1500 kg/m^3, 12 mm) settling in a 64^3 box of a viscous liquid
    (1260 kg/m^3, 1 Pa s; tau 0.74), periodic in x and y, walls in z, at `fraction` solids by
    volume (0: the same box of liquid alone, the fluid-only step on the same lattice)."""
    from parlbm.scene import scene_from_dict

    n, d = COUPLED_N, 0.012
    count = int(round(fraction * n ** 3 * 1e-9 / (math.pi / 6 * d ** 3)))
    sc = {"name": f"coupled{int(round(100 * fraction))}",
          "domain": {"size": [n * 1e-3] * 3, "dx": 1e-3, "periodic": [True, True, False],
                     "gravity": [0.0, 0.0, -9.81]},
          "time": {"end": 1.0, "dt": 1e-4}, "boundary": {"z_min": "no_slip", "z_max": "no_slip"},
          "fluid": {"density": 1260.0, "viscosity": 1.0, "collision": "trt"},
          "numerics": {"precision": precision},
          "output": {"fields": ["flag"]}}
    if count:
        sc["particles"] = {"material": [{"name": "grain", "density": 1500.0, "young_modulus": 1e6,
                                         "poisson_ratio": 0.3, "restitution": 0.3, "friction": 0.3}],
                           "group": [{"material": "grain", "shape": "sphere", "diameter": d, "count": count,
                                      "region": {"shape": "box", "min": [0.0, 0.0, 0.0], "max": [n * 1e-3] * 3},
                                      "placement": "lattice" if fraction > 0.2 else "random", "seed": 5}]}
    return scene_from_dict(sc)


COUPLED_ROUNDS = 5  # a coupled case and the fluid alone alternate in rounds of steps / 5 steps
COUPLED_WARMUP = 200  # steps before the timing: the grains move, their links are rebuilt at most steps
COUPLED_STEPS = 200  # the fewest timed steps of a coupled case (rounds of 40 steps)


def time_coupled(case: str, precision: str, steps: int) -> dict:
    """Seconds per step of a coupled run (case coupled10, coupled30: 10% and 30% solids) and of
    the fluid alone on the same lattice (coupled0), one rank, after a warm-up of
    COUPLED_WARMUP steps (the grains settle and their cells change at most steps),
    with the time of each piece of the step (where the time goes: mapping, links, force sums
    and lubrication, DEM). A coupled case also runs the fluid alone, in alternating rounds
    (COUPLED_ROUNDS), and gives `vs_fluid_step`: the median over the rounds of the ratio of
    their seconds per step, each ratio within a few seconds (the host's speed drifts by 15-30%
    between minutes)."""
    from mpi4py import MPI

    from parlbm.runner import Run

    frac = int(case[len("coupled"):]) / 100
    run = Run(_coupled_scene(frac, precision), MPI.COMM_SELF, None, progress=False)
    run.run(COUPLED_WARMUP)
    ref = None
    if frac > 0:
        ref = Run(_coupled_scene(0.0, precision), MPI.COMM_SELF, None, progress=False)
        ref.run(COUPLED_WARMUP)
    per = max(steps // COUPLED_ROUNDS, 4)
    steps = per * COUPLED_ROUNDS
    before = run.step_seconds()
    el, ratios, fluid = 0.0, [], []
    for _ in range(COUPLED_ROUNDS):
        t = time.perf_counter()
        run.run(per)
        dt = time.perf_counter() - t
        el += dt
        if ref is not None:
            t = time.perf_counter()
            ref.run(per)
            fluid.append((time.perf_counter() - t) / per)
            ratios.append(dt / per / fluid[-1])
    after = run.step_seconds()
    pieces = {k: (after[k] - before.get(k, 0.0)) / steps for k in after if after[k] - before.get(k, 0.0) > 0}
    active = run._active_cells()
    return {"case": case, "n": COUPLED_N, "precision": precision, "ranks": 1, "threads": numba.get_num_threads(),
            "steps": steps, "seconds": el, "seconds_per_step": el / steps, "active_cells": active,
            "mlups": active * steps / el / 1e6, "particles": run.particle_count,
            "bytes_per_cell": sum(b for _, b in run.memory()) / COUPLED_N ** 3, "pieces_per_step": pieces,
            **({"vs_fluid_step": float(np.median(ratios)), "vs_fluid_step_rounds": ratios,
                "fluid_seconds_per_step": float(np.median(fluid))} if ratios else {})}


def _bare_kernel_seconds(run, steps, comm) -> float:
    """Wall seconds of `steps` bare stream-collide kernel calls on the run's fluid runs (no
    halo exchange, walls, free surface or output), leaving the run's state as it was: the
    kernel writes the other population copy only, which the next step overwrites."""
    fl = run.fluid
    comm.Barrier()
    t = time.perf_counter()
    for _ in range(steps):
        fl.relax.collide(fl.parity, fl.F, fl.run_start, fl.run_len, fl.run_chunk, fl.g)
    comm.Barrier()
    return time.perf_counter() - t


def memory_table(n: int) -> list[dict]:
    """Bytes per interior cell of each phase, for each feature set (fluid; + free surface;
    + rheology; particles; fluid + particles) on one rank, and per particle of the granular
    phase: every array each phase allocates (Run.memory). Collective."""
    from mpi4py import MPI

    from parlbm.runner import Run
    from parlbm.scene import load_scene, scene_from_dict

    jobs = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "jobs", "scenes")
    sets = [("fluid", lambda: scene_from_dict(scene_dict("periodic", n, "float64"))),
            ("fluid + free surface", lambda: _dambreak3d_scene(n, "float64")),
            ("fluid + rheology + free surface", lambda: _dambreak3d_scene(n, "float64", bingham=True)),
            ("particles (dry granular)", lambda: load_scene(os.path.join(jobs, "granular_settling.toml"))),
            ("fluid + particles (coupled)", lambda: load_scene(os.path.join(jobs, "suspension_periodic.toml")))]
    rows = []
    for name, make in sets:
        run = Run(make(), MPI.COMM_SELF, None, progress=False)
        if run.granular is not None:
            run.run(2)  # the particle store grows at its first ghosts
        cells = int(run.sub.shape.prod())
        mem = dict(run.memory())
        row = {"features": name, "cells": cells, "bytes_per_cell": {k: v / cells for k, v in mem.items()
                                                                     if k != "granular"}}
        if "granular" in mem:
            row["particles"] = run.particle_count
            row["bytes_per_particle"] = mem["granular"] / max(run.particle_count, 1)
        rows.append(row)
    return rows


def _worker(args) -> int:
    from mpi4py import MPI

    res = time_case(args.case, args.size, args.precision, args.steps)
    if MPI.COMM_WORLD.Get_rank() == 0:
        print("RESULT " + json.dumps(res), flush=True)
    return 0


def _mpi_case(case, n, precision, steps, ranks) -> dict:
    return run_worker("parlbm.bench", [case, n, precision, steps], ranks)


def run_worker(module, args, ranks, what="benchmark"):
    """Run `python -m module --worker ARGS` (under mpiexec when ranks > 1, one numba thread
    per rank) and return the dict it prints on its "RESULT " line."""
    cmd = [sys.executable, "-m", module, "--worker", *(str(a) for a in args)]
    if ranks > 1:
        cmd = [os.path.join(os.path.dirname(sys.executable), "mpiexec"), "-n", str(ranks)] + cmd
    env = dict(os.environ, NUMBA_NUM_THREADS="1")
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1800)
    for line in out.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise RuntimeError(f"{what} worker failed: {out.stderr[-2000:]}")


def main_bench(args) -> int:
    from mpi4py import MPI

    if MPI.COMM_WORLD.Get_size() > 1:
        raise SystemExit("run `parlbm bench` as one process; it starts its own MPI runs")
    n = 24 if args.quick else args.size
    steps = 4 if args.quick else args.steps
    cores = numba.config.NUMBA_NUM_THREADS
    only = set(args.only.split(",")) if args.only else None
    res = {"machine": {"cores": cores, "cpu": platform.processor() or platform.machine(),
                       "numba": numba.__version__, "numpy": np.__version__}, "cases": []}
    print(f"parlbm bench: {cores} cores, box {n}^3, {steps} steps per case")
    bw = {}
    for th in sorted({1, cores}):
        bw[th] = triad_bandwidth(th, n=1 << (20 if args.quick else 26))
        print(f"  STREAM triad, {th} thread(s): {bw[th]:.1f} GB/s")
    res["bandwidth_gbs"] = {str(k): v for k, v in bw.items()}
    plan = []  # (case, precision, ranks, threads, size)
    for case in ("periodic", "walled"):
        for prec in ("float64", "float32"):
            for th in sorted({1, cores}):
                plan.append((case, prec, 1, th, n))
            plan.append((case, prec, 2, 1, n))
    plan.append(("solid90", "float64", 1, cores, n))
    plan.append(("dambreak", "float64", 1, cores, n))
    plan.append(("dambreak", "float64", 2, 1, n))
    # The 3-D tank at n (n = 128: 82 MB of populations, which may fit a large last-level
    # cache) and at 2n (690 MB: from memory, like the periodic box).
    for size in (n, 2 * n):
        plan.append(("tank3d", "float64", 1, cores, size))
        plan.append(("dambreak3d", "float64", 1, cores, size))
    plan.append(("dambreak3d_run", "float64", 1, cores, n))
    plan.append(("dambreak3d", "float64", 2, 1, n))
    for case in ("coupled0", "coupled10", "coupled30"):  # the coupled step against the fluid alone
        plan.append((case, "float64", 1, 1, COUPLED_N))
    if cores > 1:  # and on all cores (the links' kernel has threads, the map and the DEM not)
        plan += [(case, "float64", 1, cores, COUPLED_N) for case in ("coupled10", "coupled30")]
    # the load balancer on the dam break of case dambreak: 1 rank x all cores before and after
    # 2 ranks static and balanced (the machine drifts by 15-30% from minute to minute: the
    # threads' reference is the mean of the two), and 4 ranks of one thread each
    # (oversubscribed on a 2-core machine)
    plan.append(("balance_static", "float64", 1, cores, n))
    plan += [("balance_static", "float64", 2, 1, n), ("balance_on", "float64", 2, 1, n),
             ("balance_static", "float64", 1, cores, n)]
    plan += [("balance_static", "float64", 4, 1, n), ("balance_on", "float64", 4, 1, n)]
    if args.quick:  # a smoke test of every kind of case, well under 30 s: one MPI run, no 2n, no whole run
        plan = [("periodic", "float64", 1, cores, n), ("periodic", "float32", 1, cores, n),
                ("walled", "float64", 1, cores, n), ("periodic", "float64", 2, 1, n),
                ("solid90", "float64", 1, cores, n), ("tank3d", "float64", 1, cores, n),
                ("dambreak3d", "float64", 1, cores, n)]  # (the 2-D dam break's set-up alone takes ~12 s)
    res["memory"] = memory_table(n)
    print("  memory per cell (bytes, every array of each phase):")
    for row in res["memory"]:
        cells = ", ".join(f"{k} {v:.0f}" for k, v in row["bytes_per_cell"].items())
        extra = f"; {row['bytes_per_particle']:.0f} per particle" if "bytes_per_particle" in row else ""
        print(f"    {row['features']:32s} {cells or '-'}{extra}")
    print(f"  {'case':14s} {'size':>4s} {'prec':7s} {'ranks':>5s} {'thr':>3s} {'MLUPS':>7s} {'roofline':>8s} "
          f"{'ms/step':>8s} {'B/cell':>7s} {'vs bare':>7s}")
    for case, prec, ranks, th, size in plan:
        if only and case not in only:
            continue
        if case.startswith("coupled"):
            numba.set_num_threads(th)
            r = time_coupled(case, prec, 4 if args.quick else max(steps, COUPLED_STEPS))
        elif ranks == 1:
            numba.set_num_threads(th)
            r = time_case(case, size, prec, steps)
        else:
            r = _mpi_case(case, size, prec, steps, ranks)
        itemsize = 8 if prec == "float64" else 4
        bw_all = bw[min(cores, max(bw))]
        r["roofline_mlups"] = bw_all * 1e9 / (2 * Q * itemsize) / 1e6
        r["roofline_fraction"] = r["mlups"] / r["roofline_mlups"]
        res["cases"].append(r)
        if "imbalance" in r:
            more = (f"; {r['rebalance_count']} re-splits ({r['resplit_seconds']:.2f} s, first steps after them "
                    f"{r['first_step_seconds']:.2f} s, {r['first_step_excess_seconds']:.2f} s more than other steps; "
                    f"overhead {r['resplit_overhead']:.1%} of the run), "
                    f"the balancer's average {r['balancer_mean_imbalance']:.3f}"
                    if "rebalance_count" in r else "")
            print(f"  {case} on {ranks} x {r['threads']}: {r['seconds']:.1f} s, imbalance {r['imbalance']:.3f}{more}",
                  flush=True)
        print(f"  {case:14s} {size:4d} {prec:7s} {ranks:5d} {r['threads']:3d} {r['mlups']:7.1f} "
              f"{r['roofline_fraction']:8.0%} {1e3 * r['seconds_per_step']:8.2f} {r['bytes_per_cell']:7.0f} "
              f"{r.get('full_step_vs_bare_kernel', float('nan')):7.2f}", flush=True)
    # summary ratios: (name, numerator case, denominator case, field), fp64 cases keyed by
    # (case, size, ranks, threads); 1 rank x all cores at size n unless noted
    def key(case, size=n, ranks=1, threads=cores):
        return case, size, ranks, threads

    ratios = [
        ("ranks2_vs_threads2", key("periodic", ranks=2, threads=1), key("periodic"), "mlups"),
        # 1 rank x all threads against as many ranks x 1 thread (the target: >= 0.95)
        ("threads2_vs_ranks2", key("periodic"), key("periodic", ranks=2, threads=1), "mlups"),
        ("solid90_speedup_per_step", key("periodic"), key("solid90"), "seconds_per_step"),
        # cost per active cell of a free-surface step relative to the fluid-only kernel
        ("freesurface_cost_per_cell", key("periodic"), key("dambreak"), "mlups"),
        ("freesurface3d_cost_per_cell", key("periodic"), key("dambreak3d"), "mlups"),
        # the same against the fluid kernel on the same tank (walls and all), filled
        ("freesurface3d_cost_per_cell_same_tank", key("tank3d"), key("dambreak3d"), "mlups"),
        # over the whole dam break, splash included, not steps 200-240 only
        ("freesurface3d_run_cost_per_cell_same_tank", key("tank3d"), key("dambreak3d_run"), "mlups"),
        ("freesurface3d_cost_per_cell_same_tank_2n", key("tank3d", 2 * n), key("dambreak3d", 2 * n), "mlups"),
    ]
    # the balanced dam break: wall seconds of static / balanced on 2 ranks, and of 1 rank x all
    # cores / 2 balanced ranks (> 1: the balanced ranks are faster)
    ratios += [("balance_speedup_2_ranks", key("balance_static", n, 2, 1), key("balance_on", n, 2, 1), "seconds"),
               ("balance_speedup_4_ranks_oversubscribed", key("balance_static", n, 4, 1), key("balance_on", n, 4, 1),
                "seconds")]
    # the coupled step against the fluid-only step on the same lattice (seconds per step; the
    # coupled cases measure it themselves, alternating with the fluid alone: below)
    for frac in (10, 30):
        ratios.append((f"coupled{frac}_vs_fluid_step", key(f"coupled{frac}", COUPLED_N, 1, 1),
                       key("coupled0", COUPLED_N, 1, 1), "seconds_per_step"))
    by = {(c["case"], c["n"], c["ranks"], c["threads"]): c for c in res["cases"] if c["precision"] == "float64"}
    summary = {name: by[num][field] / by[den][field] for name, num, den, field in ratios if num in by and den in by}
    threads = [c["seconds"] for c in res["cases"] if c["precision"] == "float64"
               and (c["case"], c["n"], c["ranks"], c["threads"]) == key("balance_static", n, 1, cores)]
    if threads and key("balance_on", n, 2, 1) in by:  # the mean of the runs before and after
        summary["balance_2_ranks_vs_threads"] = float(np.mean(threads)) / by[key("balance_on", n, 2, 1)]["seconds"]
    for frac in (10, 30):  # measured in alternating rounds, when the case ran (time_coupled)
        for th, suffix in ((1, ""), (cores, f"_{cores}_threads")):
            c = by.get(key(f"coupled{frac}", COUPLED_N, 1, th), {})
            if "vs_fluid_step" in c and (th == 1 or cores > 1):
                summary[f"coupled{frac}_vs_fluid_step{suffix}"] = c["vs_fluid_step"]
    for c in res["cases"]:
        if "pieces_per_step" in c and c["particles"]:
            top = sorted(c["pieces_per_step"].items(), key=lambda kv: -kv[1])
            print(f"  {c['case']} ({c['particles']} spheres) ms per step: "
                  + ", ".join(f"{k} {1e3 * v:.2f}" for k, v in top))
    if key("periodic") in by:  # the full step through the solver against the bare kernel, same run
        summary["full_step_vs_bare_kernel"] = by[key("periodic")]["full_step_vs_bare_kernel"]
    res["summary"] = summary
    for k, v in summary.items():
        print(f"  {k}: {v:.2f}")
    write_result(args.json, res)
    return 0


def write_result(path, res):
    """Write a benchmark's result dict as JSON (creating the folder) and say where."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as fh:
        json.dump(res, fh, indent=2)
    print(f"  written {path}")


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser()
    p.add_argument("--worker", nargs=4, metavar=("CASE", "N", "PRECISION", "STEPS"))
    a = p.parse_args()
    case, n, prec, steps = a.worker
    from parlbm.cli import guarded

    raise SystemExit(guarded(_worker, argparse.Namespace(case=case, size=int(n), precision=prec, steps=int(steps))))
