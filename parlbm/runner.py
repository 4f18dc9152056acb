"""`parlbm run`: a scene becomes a distributed simulation with its output writers.

`build(scene, comm, out_dir)` is the Python entry point (tests use it); `main_run(args)`
is the command line one. Everything here is collective over `comm`.
"""
from __future__ import annotations

import math
import os
import sys
import time as _time

import numpy as np

from decomposition.cartesian import ProcessGrid, Subdomain
from parlbm import boundaries
from parlbm.errors import InstabilityError, StabilityError, UserError
from parlbm.fluid import Fluid
from parlbm.simulation import Schedule, Simulation
from parlbm.units import LatticeParams, assess

# Lattice speed beyond which a run is declared unstable (Mach ~0.7: far outside validity).
U_RUNAWAY = 0.4
CHECK_EVERY = 100  # steps between NaN / runaway checks

SERIES_BASE = ["time", "step", "fluid_mass", "boundary_mass_in", "kinetic_energy", "max_velocity", "front_position_x",
               "tau_clipped_fraction", "imbalance", "wall_seconds", "mlups", "particle_count"]
ALL_FIELDS = ("fill", "flag", "velocity", "density", "pressure", "viscosity", "shear_rate")


class Run:
    """A scene set up on this rank: grid, subdomain, fluid, writers, simulation."""

    # Checkpoint/restart and stopping (parlbm.checkpoint).
    schedules: dict = {}        # name -> Schedule of the output callbacks (their state is checkpointed)
    last_checkpoint = None      # (step, path) of the newest checkpoint written or read
    checkpoint_seconds = None   # wall seconds the last checkpoint took
    stop_request = None         # checkpoint.StopRequest while signals / the wall time are watched
    stop_reason = None          # why the run stopped early: "SIGTERM", "SIGUSR1" or "wall time"

    def __init__(self, scene, comm, out_dir=None, progress=True, cuts=None):
        """`cuts`: the process grid's per-axis cut positions (decomposition.cartesian.ProcessGrid;
        default: the equal split)."""
        self.scene, self.comm, self.out_dir = scene, comm, out_dir
        self.units = p = LatticeParams.from_scene(scene)
        self.verdicts = assess(p, scene)
        errors = [v for v in self.verdicts if v.level == "error"]
        if errors:
            raise StabilityError(errors[0].message)
        if progress and comm.Get_rank() == 0:
            for v in self.verdicts:
                if v.level == "warn":
                    print(f"warning: {v.message}", file=sys.stderr, flush=True)
        if scene.fluid is None:
            raise UserError("a scene without [fluid] is a dry granular run: use GranularRun (parlbm run does)")
        dims = scene.parallel.grid
        self.grid = ProcessGrid(comm, p.shape, scene.domain.periodic, dims, cuts)
        self.sub = Subdomain(self.grid)
        self.table = boundaries.BoundaryTable(scene, p)
        flag, bid = boundaries.build_flags(scene, p, self.sub)
        dtype = np.float32 if scene.numerics.precision == "float32" else np.float64
        from parlbm.rheology import Rheology

        self.rheology = Rheology.from_scene(scene.fluid, p)  # None: constant tau, no cost
        self.fluid = Fluid(self.sub, flag, bid, self.table, p.tau, scene.fluid.collision,
                           p.gravity_lattice, dtype, scene.fluid.trt_magic, self.rheology)
        self.fs = None
        fill = boundaries.fill_fraction(scene, p, self.sub)
        non_solid = flag != boundaries.SOLID
        has_gas = bool(comm.allreduce(bool((fill[1:-1, 1:-1, 1:-1][non_solid[1:-1, 1:-1, 1:-1]] < 1.0).any()),
                                      op=_lor()))
        if has_gas:  # free-surface run; a fully filled scene pays nothing for it
            from parlbm.freesurface import FreeSurface

            self.fs = FreeSurface(self.fluid)
            depth = boundaries.liquid_depth(scene, p, self.sub)
            rho0 = np.exp(3.0 * float(np.linalg.norm(p.gravity_lattice)) * depth)
            self.fs.initialise(fill, rho0)
        else:
            self.fluid.initialise(rho=self._hydrostatic_rho())
        self.active_cells = int(comm.allreduce(self._active_cells()))
        self.compute_seconds = 0.0
        self.sim = Simulation(comm, p.dt, self._advance, p.steps, cells=lambda: self.active_cells,
                              progress=progress, before_first=self._compile_notice)
        self._last_series = (0, _time.perf_counter(), 0.0)
        if out_dir is not None:
            self._setup_output()

    # -- physics -------------------------------------------------------------------------
    def _hydrostatic_rho(self):
        """rho = exp(3 g.x) along non-periodic axes (lattice units, mean about 1): starts at rest."""
        g = np.array(self.units.gravity_lattice)
        raw = self.sub.global_indices(wrapped=True)
        phi = 0.0
        for a in range(3):
            if self.grid.periodic[a] or g[a] == 0:
                continue
            x = raw[a] + 0.5 - self.grid.global_shape[a] / 2
            shape = [1, 1, 1]
            shape[a] = -1
            phi = phi + 3.0 * g[a] * x.reshape(shape)
        return np.exp(phi) * np.ones(self.sub.ghosted_shape)

    def _kernels(self):
        """(shape-specific generated kernels, shape-independent kernels) this run calls, for
        the compile notice."""
        from parlbm.kernels import boundary as kb

        static = [kb.fill_links, kb.pull_moments]
        if self.fs is not None:
            from parlbm.kernels import freesurface as kf

            static += [kf.interface_exchange_collide, kf.interface_exchange, kf.runs_and_interface]
        return list(self.fluid.kernels), static

    def _compile_notice(self):
        """Rank 0, before the first step: say what the first step compiles (numba, on a cold
        kernel cache) and return what prints its time after that step; None when all is cached."""
        from parlbm.kernels.codegen import _cache_dir, on_disk

        generated, static = self._kernels()
        cold_static = not all(on_disk(k) for k in static)
        cold_shape = not all(on_disk(k) for k in generated)
        if not (cold_static or cold_shape):
            return None
        what = []
        if cold_static:
            what.append("the solver's kernels (first run after installation; tools/setup.sh compiles them ahead)")
        if cold_shape:
            shape = " x ".join(str(int(n)) for n in self.sub.shape)
            what.append(f"the kernels of block {shape} (first run of this block shape, cached in {_cache_dir()})")
        print("compiling " + " and ".join(what) + " ...", flush=True)
        return lambda seconds: print(f"kernels compiled and first step done in {seconds:.1f} s", flush=True)

    def _active_cells(self):
        return self.fluid.fluid_cells + (len(self.fs.icells) if self.fs else 0)

    def _advance(self):
        t = _time.perf_counter()
        if self.fs is not None:
            self.fs.step()
        else:
            self.fluid.step()
        self.compute_seconds += _time.perf_counter() - t
        if self.sim.step % CHECK_EVERY == CHECK_EVERY - 1:
            self.check_stability()

    def check_stability(self, moments=None):
        """Stop the run (InstabilityError on every rank) on NaN or runaway speed. Collective."""
        rho, u = moments if moments is not None else self.fluid.moments()
        speed = np.sqrt((u * u).sum(axis=-1))
        bad = ~np.isfinite(rho) | ~np.isfinite(speed) | (speed > U_RUNAWAY)
        info = None
        if bad.any():
            i, j, k = (int(v) for v in np.argwhere(bad)[0])
            gi = [i + int(self.sub.start[0]), j + int(self.sub.start[1]), k + int(self.sub.start[2])]
            x = [(g + 0.5) * self.units.dx for g in gi]
            info = (f"instability at step {self.sim.step + 1} (t = {self.units.time_si(self.sim.step + 1):.6g} s): "
                    f"cell {tuple(gi)} at ({x[0]:.4g}, {x[1]:.4g}, {x[2]:.4g}) m has rho = {rho[i, j, k]:.6g}, "
                    f"|u| = {speed[i, j, k]:.6g} (lattice; limit {U_RUNAWAY}): lower dt or increase the viscosity")
        infos = self.comm.allgather(info)
        first = next((m for m in infos if m is not None), None)
        if first is not None:
            raise InstabilityError(first)

    # -- diagnostics -----------------------------------------------------------------------
    def diagnostics(self):
        """One series row (SI units). Collective. Sums are decomposition-independent."""
        from parlbm.diagnostics import exact_sum

        p, comm = self.units, self.comm
        rho, u = self.fluid.moments()
        self.check_stability((rho, u))
        flag = self.fluid.flag[1:-1, 1:-1, 1:-1]
        fluid = (flag == boundaries.FLUID) | (flag == boundaries.INTERFACE)
        fill = self.fill()
        cell_mass = p.density * p.dx**3
        mass = self.liquid_mass() * cell_mass
        u2 = (u * u).sum(axis=-1)
        # the liquid's: an interface cell holds fill * rho of it (a splash of nearly empty
        # cells counted at full density overstated a drop's energy by 29%)
        ke = exact_sum(comm, 0.5 * (fill * rho * u2)[fluid]) * cell_mass * (p.dx / p.dt) ** 2
        umax = comm.allreduce(float(np.sqrt(u2.max())) if u2.size else 0.0, op=_max())
        xs = np.nonzero((fill >= 0.5).any(axis=(1, 2)))[0]
        front_local = (int(xs.max()) + int(self.sub.start[0]) + 1) * p.dx if xs.size else -math.inf
        front = comm.allreduce(front_local, op=_max())
        step0, wall0, comp0 = self._last_series
        now = _time.perf_counter()
        steps = self.sim.step - step0
        wall = max(now - wall0, 1e-12)
        comp = self.compute_seconds - comp0
        cmax = comm.allreduce(comp, op=_max())
        cmean = comm.allreduce(comp) / comm.Get_size()
        self._last_series = (self.sim.step, now, self.compute_seconds)
        row = {"time": self.sim.time, "step": self.sim.step, "fluid_mass": mass,
               "boundary_mass_in": self.fluid.boundary_inflow_global(comm) * cell_mass, "kinetic_energy": ke,
               "max_velocity": p.velocity_si(umax), "front_position_x": front if math.isfinite(front) else "",
               "tau_clipped_fraction": self.clipped_fraction(), "imbalance": cmax / cmean if cmean > 0 else 1.0,
               "wall_seconds": now - self.sim.wall_start if self.sim.wall_start else 0.0,
               "mlups": steps * self._count_active_cells() / wall / 1e6 if steps else 0.0,
               "particle_count": 0}
        forces = self.fluid.obstacle_forces_global(comm)
        for o, obst in enumerate(self.scene.obstacles):
            fo = p.force_si(forces[o])
            for a, ax in enumerate("xyz"):
                row[f"obstacle.{obst.name}.force_{ax}"] = float(fo[a])
        return row

    def _count_active_cells(self):
        """Active cells of the whole run now; kept for the progress line. Collective."""
        self.active_cells = int(self.comm.allreduce(self._active_cells()))
        return self.active_cells

    def clipped_fraction(self):
        """Fraction of the active cells whose relaxation time was clipped in the last step. Collective."""
        n = self.fluid.clipped_cells() + (self.fs.clipped_cells() if self.fs is not None else 0)
        total = self.comm.allreduce(self._active_cells())
        return self.comm.allreduce(n) / total if total else 0.0

    def shear_rate(self):
        """Shear rate (1/s) of the interior cells from the non-equilibrium stress. Local."""
        from parlbm.rheology import shear_rate

        fl, p = self.fluid, self.units
        tau = fl.tau_field if fl.rheology is not None else np.full(fl.G, fl.tau)
        out = np.zeros(tuple(int(s) for s in self.sub.shape))
        shear_rate(fl.F, fl.parity * 19 * fl.G, np.array(fl.shape), *fl.g, fl.flag, boundaries.FLUID, tau, out)
        return out / p.dt

    def fill(self):
        """Liquid fraction of the interior cells (fluid 1, interface m/rho, gas and solid 0)."""
        if self.fs is not None:
            return self.fs.fill()
        return (self.fluid.flag[1:-1, 1:-1, 1:-1] == boundaries.FLUID).astype(np.float64)

    def liquid_mass(self):
        """Liquid mass of the whole run in lattice units (fluid populations + interface mass),
        the same on any decomposition. Collective."""
        from parlbm.diagnostics import cell_liquid_mass, exact_sum

        fl = self.fluid
        mass = self.fs.flat["mass"] if self.fs is not None else np.zeros(1)
        out = np.zeros(tuple(int(v) for v in self.sub.shape))
        cell_liquid_mass(fl.F, fl.parity * 19 * fl.G, fl.G, np.array(fl.shape), fl.flag.ravel(order="K"), mass, out)
        return exact_sum(self.comm, out)

    def fields(self, names=ALL_FIELDS):
        """SI fields of this rank's interior block, by snapshot name (only those asked for). Local."""
        p = self.units
        rho, u = self.fluid.moments()
        flag = self.fluid.flag[1:-1, 1:-1, 1:-1].copy()
        fluid = (flag == boundaries.FLUID) | (flag == boundaries.INTERFACE)
        make = {
            "fill": self.fill,
            "flag": lambda: flag,
            "velocity": lambda: np.asarray(p.velocity_si(u)) * fluid[..., None],
            "density": lambda: np.where(fluid, rho * p.density, 0.0),
            "pressure": lambda: np.where(fluid, p.pressure_si(rho), 0.0),
            # apparent viscosity (Pa s) from the local relaxation time
            "viscosity": lambda: np.where(fluid, (self.fluid.tau_interior() - 0.5) / 3.0 * p.dx**2 / p.dt
                                          * rho * p.density, 0.0),
            "shear_rate": lambda: self.shear_rate() * fluid,
        }
        return {n: make[n]() for n in names}

    # -- output ------------------------------------------------------------------------------
    def _setup_output(self):
        p, scene, comm = self.units, self.scene, self.comm
        self._open_output({"scene": scene.raw, "lattice": p.to_dict(), "ranks": comm.Get_size(),
                           "process_grid": list(self.grid.dims), "tau": p.tau,
                           "omega": [self.fluid.omp, self.fluid.omm]}, SERIES_BASE)

    def _open_output(self, info, series_columns):
        """Output folder, run.json (`info`), series.csv (the columns plus one force per
        obstacle and axis), the snapshot writer and the output schedules. Collective."""
        from parlbm import output

        comm = self.comm
        if comm.Get_rank() == 0:
            os.makedirs(os.path.join(self.out_dir, "snapshots"), exist_ok=True)
        comm.Barrier()
        self._run_info = info
        output.write_run_json(comm, self.out_dir, info)
        cols = series_columns + [f"obstacle.{o.name}.force_{a}" for o in self.scene.obstacles for a in "xyz"]
        self.series = output.SeriesWriter(comm, self.out_dir, cols)
        self.snapshots = self._snapshot_writer()
        self._add_output_schedules()

    def _snapshot_writer(self):
        """SnapshotWriter with the scene's output options (region, stride, precision,
        compression). Collective."""
        from parlbm import output

        o, p = self.scene.output, self.units
        compression = None if o.compression == "none" else o.compression
        try:
            return output.SnapshotWriter(self.comm, self.out_dir, (0.0, 0.0, 0.0), p.dx, p.shape, o.precision,
                                         region=o.region_cells(p.dx, p.shape), stride=o.stride,
                                         compression=compression, compression_level=o.compression_level)
        except ValueError as exc:
            if compression is None:
                raise
            # the same answer on every rank (library capability)
            raise UserError(f'output.compression = "{o.compression}": not available here ({exc}); '
                            'use output.compression = "none"') from None

    def _add_output_schedules(self):
        """Snapshot, series and checkpoint callbacks on the scene's simulated-time schedules."""
        out = self.scene.output
        self.schedules = {"snapshot": Schedule.every_time(out.every),
                          "series": Schedule.every_time(out.series_every or out.every)}
        self.sim.add_callback(self.schedules["snapshot"], lambda s: self.write_snapshot())
        self.sim.add_callback(self.schedules["series"], lambda s: self.write_series())
        if out.checkpoint_every:
            self.schedules["checkpoint"] = Schedule.every_time(out.checkpoint_every)
            self.sim.add_callback(self.schedules["checkpoint"], lambda s: self.write_checkpoint())

    def write_series(self):
        self.series.append(self.diagnostics())

    def write_snapshot(self):
        names = [n for n in self.scene.output.fields if n in ALL_FIELDS]
        f = self.fields(names)
        off = tuple(int(s) for s in self.sub.start)
        self.snapshots.write(self.sim.step, self.sim.time, self.units.dt, {n: (f[n], off) for n in names})

    # -- checkpoint / restart (parlbm.checkpoint) -----------------------------------------------
    def state(self):
        """Checkpoint registry: {name: (kind, data)}, see parlbm.checkpoint. Local."""
        f = self.fluid
        st = {"fluid/f": ("field", f.copy(f.parity)[:, 1:-1, 1:-1, 1:-1])}
        if self.table.has_open_faces():  # the mass budget of scenes with open faces (one row per rank)
            # the exact fixed-point integer (Fluid.boundary_inflow) as two int64 words
            st["fluid/boundary_inflow"] = ("particles", {"id": np.array([self.comm.Get_rank()]),
                                                         "inflow_hi": np.array([f.boundary_inflow >> 62], np.int64),
                                                         "inflow_lo": np.array([f.boundary_inflow & (2**62 - 1)],
                                                                               np.int64)})
        if f.rheology is not None:  # the relaxation times start the next step's Newton iteration
            st["fluid/tau"] = ("field", f.tau_field.reshape(f.shape, order="F")[1:-1, 1:-1, 1:-1])
        if self.fs is not None:  # flags, mass and fill change with the free surface
            st["fluid/flag"] = ("field", f.flag[1:-1, 1:-1, 1:-1])
            st["freesurface/mass"] = ("field", self.fs.mass[1:-1, 1:-1, 1:-1])
            st["freesurface/phi"] = ("field", self.fs.phi[1:-1, 1:-1, 1:-1])
        return st

    def load_state(self, state):
        """Put back what state() returned (from a checkpoint; any rank count). Collective;
        the caller then runs fluid.prepare()."""
        f = self.fluid
        f.copy(f.parity)[:, 1:-1, 1:-1, 1:-1] = state["fluid/f"][1]
        if "fluid/boundary_inflow" in state:  # the total goes to rank 0
            rec = state["fluid/boundary_inflow"][1]
            total = sum((int(h) << 62) + int(lo) for h, lo in zip(rec["inflow_hi"], rec["inflow_lo"]))
            f.boundary_inflow = total if self.comm.Get_rank() == 0 else 0
        if f.rheology is not None:
            f.tau_field.reshape(f.shape, order="F")[1:-1, 1:-1, 1:-1] = state["fluid/tau"][1]
        if self.fs is not None:
            fs = self.fs
            f.flag[1:-1, 1:-1, 1:-1] = state["fluid/flag"][1]
            fs.mass[1:-1, 1:-1, 1:-1] = state["freesurface/mass"][1]
            fs.phi[1:-1, 1:-1, 1:-1] = state["freesurface/phi"][1]
            fs.h_full[f.parity].exchange()
            for h in (fs.h_flag, fs.h_mass, fs.h_phi):
                h.exchange()
            fs.rebuild()

    def write_checkpoint(self):
        """DIR/checkpoints/NNNNNNNN for the current step (once per step). Collective."""
        from parlbm import checkpoint

        if self.last_checkpoint is not None and self.last_checkpoint[0] == self.sim.step:
            return self.last_checkpoint[1]
        t = _time.perf_counter()
        path = checkpoint.write_checkpoint(self)
        self.checkpoint_seconds = self.comm.allreduce(_time.perf_counter() - t, op=_max())
        self.last_checkpoint = (self.sim.step, path)
        return path

    def watch_stop(self, request):
        """Check `request` (checkpoint.StopRequest) after every step; stop when it says so."""
        self.stop_request = request

        def check(sim):
            reason = request.check(self) if request.due(sim.step) else None
            if reason is not None:
                self.stop_reason = reason
                sim.stop_step = sim.step

        self.sim.add_callback(Schedule.every_steps(1), check)

    def run(self, steps=None):
        """Run to time.end (or `steps` more steps). Writes the initial and final output and a
        checkpoint at the end; a stop request (signal, wall time) writes only the checkpoint.
        Collective."""
        if steps is not None:
            self.sim.stop_step = self.sim.step + steps
        if self.out_dir is not None and self.sim.step == 0:
            self.write_series()
            self.write_snapshot()
        self.sim.run()
        if self.out_dir is not None and self.stop_reason is None:
            if self.sim.step != self._last_series[0]:
                self.write_series()
            last = self.snapshots_written_at()
            if last != self.sim.step:
                self.write_snapshot()
        if self.out_dir is not None:
            self.write_checkpoint()
            self.write_timings()
        return self

    def step_seconds(self):
        """Wall seconds per named piece of the time step on this rank, since the start of this
        process (parlbm.timing), and the output callbacks'. Local."""
        secs = dict(self.fluid.laps.seconds) if self.fluid is not None else {}
        if getattr(self, "granular", None) is not None:
            secs.update({f"dem: {k}": v for k, v in self.granular.timers.items()})
        secs["output, diagnostics, checkpoints"] = self.sim.callback_seconds
        return secs

    def write_timings(self):
        """Where the time went (max and mean over ranks per piece of the step): printed by rank
        0 with the progress lines and kept in run.json as time_per_step_piece. Collective."""
        from parlbm import output
        from parlbm.timing import format_table, phase_table

        rows = phase_table(self.comm, self.step_seconds())
        steps = self.sim.step
        if self.sim.progress:
            print(format_table(rows, steps), flush=True)
        info = dict(self._run_info)
        info["time_per_step_piece"] = {"steps": steps, "ranks": self.comm.Get_size(),
                                       "pieces": [{"name": n, "seconds_max": mx, "seconds_mean": mean,
                                                   "share": share} for n, mx, mean, share in rows]}
        output.write_run_json(self.comm, self.out_dir, info)

    def snapshots_written_at(self):
        d = os.path.join(self.out_dir, "snapshots")
        names = sorted(n for n in os.listdir(d) if n.endswith(".h5")) if os.path.isdir(d) else []
        return int(names[-1][:8]) if names else -1


class GranularRun(Run):
    """A dry granular scene ([particles], no [fluid]): DEM only, with walls and obstacles.

    The clock steps at the DEM time step; snapshots hold the particles; series.csv holds the
    particle columns; checkpoints hold every particle record (springs, Gear derivatives)."""

    def __init__(self, scene, comm, out_dir=None, progress=True, cuts=None):
        from parlbm.dem import Granular

        if not scene.has_particles:
            raise UserError(NOTHING_TO_SIMULATE)
        self.scene, self.comm, self.out_dir = scene, comm, out_dir
        self.units = p = LatticeParams.from_scene(scene)
        self.grid = ProcessGrid(comm, p.shape, scene.domain.periodic, scene.parallel.grid, cuts)
        self.sub = Subdomain(self.grid)
        self.fluid = self.fs = self.rheology = None
        self.granular = g = Granular(scene, comm, self.grid)
        self.compute_seconds = 0.0
        self.active_cells = 0
        steps = max(1, math.ceil(scene.time.end / g.dt - 1e-9))
        self.particle_count = g.diagnostics()["particle_count"]  # updated at each series row
        self.sim = Simulation(comm, g.dt, self._advance, steps, cells=lambda: self.particle_count,
                              progress=progress, unit="particle-steps/s", before_first=self._compile_notice)
        self._last_series = (0, _time.perf_counter(), 0.0)
        if out_dir is not None:
            self._setup_output()

    def _kernels(self):
        from parlbm.kernels import dem as K

        return [], [K.gear_predict, K.gear_correct]

    def _advance(self):
        t = _time.perf_counter()
        self.granular.step()
        self.compute_seconds += _time.perf_counter() - t

    def _setup_output(self):
        scene, comm = self.scene, self.comm
        self._open_output({"scene": scene.raw, "dem_dt": self.granular.dt, "ranks": comm.Get_size(),
                           "process_grid": list(self.grid.dims), "dx": self.units.dx,
                           "steps": self.sim.stop_step}, GRANULAR_SERIES)

    def diagnostics(self):
        comm = self.comm
        now = _time.perf_counter()
        step0, wall0, comp0 = self._last_series
        comp = self.compute_seconds - comp0
        cmax, cmean = comm.allreduce(comp, op=_max()), comm.allreduce(comp) / comm.Get_size()
        self._last_series = (self.sim.step, now, self.compute_seconds)
        row = {"time": self.sim.time, "step": self.sim.step, "imbalance": cmax / cmean if cmean > 0 else 1.0,
               "wall_seconds": now - self.sim.wall_start if self.sim.wall_start else 0.0}
        row.update(self.granular.diagnostics())
        self.particle_count = row["particle_count"]
        row["particles_removed"] = self.granular.particles_removed()
        forces = self.granular.obstacle_forces()  # N, the grains' force on each obstacle
        for o, obst in zip(forces, self.scene.obstacles):
            for a, ax in enumerate("xyz"):
                row[f"obstacle.{obst.name}.force_{ax}"] = float(o[a])
        return row

    def write_snapshot(self):
        g, out = self.granular, self.scene.output
        parts = comps = None
        if out.particles:
            parts = g.snapshot_particles()
            if len(g.shapes) > 1:  # clumps in the scene: their component spheres too
                comps = g.snapshot_components()
        fields = {}
        if "flag" in out.fields:
            if not hasattr(self, "_flag"):
                flag, _ = boundaries.build_flags(self.scene, self.units, self.sub)
                inner = flag[1:-1, 1:-1, 1:-1]
                self._flag = np.where(inner == boundaries.SOLID, inner, boundaries.GAS).astype(np.uint8)
            # no fluid: the flag field shows the obstacles (3) in the empty space (0)
            fields["flag"] = (self._flag, tuple(int(v) for v in self.sub.start))
        self.snapshots.write(self.sim.step, self.sim.time, g.dt, fields, particles=parts, components=comps)

    def state(self):
        g = self.granular
        st = g.state()
        rec = st["particles"]
        return {"dem/particles": ("particles", {k: rec[k] for k in rec.dtype.names}),
                "dem/clock": ("global", np.array([st["step"], st["time"], st["dt"], float(st["primed"])]))}

    def load_state(self, state):
        g = self.granular
        cols = state["dem/particles"][1]
        n = len(cols["id"])
        rec = np.empty(n, dtype=g.store.record_dtype)
        for k in rec.dtype.names:
            rec[k] = cols[k]
        step, t, dt, primed = state["dem/clock"][1]
        g.load_state({"particles": rec, "step": int(step), "time": float(t), "dt": float(dt), "primed": bool(primed)})


GRANULAR_SERIES = ["time", "step", "particle_count", "particle_kinetic_energy", "contact_count",
                   "particles_removed", "imbalance", "wall_seconds"]


NOTHING_TO_SIMULATE = "the scene has neither [fluid] nor [particles]: nothing to simulate"


def unsupported(scene):
    """Why this build cannot run `scene` (a UserError), or None. `check` and `run` both ask,
    so they give the same verdict. Not collective."""
    if scene.fluid is None and not scene.has_particles:
        return UserError(NOTHING_TO_SIMULATE)
    if scene.fluid is not None and scene.has_particles:
        return UserError("fluid-particle coupling is not available yet: a scene with [fluid] and [particles] "
                         "cannot run in this build")
    return None


def make_run(scene, comm, out_dir=None, progress=True):
    """The Run for a scene: fluid (with or without free surface) or dry granular. Collective."""
    refusal = unsupported(scene)
    if refusal is not None:
        raise refusal
    if scene.fluid is None:
        return GranularRun(scene, comm, out_dir, progress)
    return Run(scene, comm, out_dir, progress)


def _max():
    from mpi4py import MPI

    return MPI.MAX


def _lor():
    from mpi4py import MPI

    return MPI.LOR


def main_run(args) -> int:
    from mpi4py import MPI

    from parlbm.scene import load_scene

    from parlbm import checkpoint

    comm = MPI.COMM_WORLD
    stop = checkpoint.StopRequest(getattr(args, "wall_time", None), getattr(args, "wall_start", None)).install()
    scene = load_scene(args.scene, args.set)
    restart = None
    if args.restart:
        restart = checkpoint.begin_restart(comm, args.restart, scene, args.out)
    out = args.out or (restart.out if restart else os.path.join("runs", scene.name))
    run = make_run(scene, comm, out, progress=not args.quiet)
    if restart is not None:
        checkpoint.finish_restart(run, restart)
        if comm.Get_rank() == 0 and not args.quiet:
            print(f"restarted from {restart.path} at step {restart.step}", flush=True)
    run.watch_stop(stop)
    if comm.Get_rank() == 0 and not args.quiet:
        p = run.units
        if run.fluid is None:  # particle_count: summed over the ranks when the run was built
            print(f"parlbm run {scene.name}: dry granular, {run.particle_count} particles on "
                  f"{comm.Get_size()} rank(s), grid {list(run.grid.dims)}, DEM dt = {run.granular.dt:.4g} s, "
                  f"{run.sim.stop_step} steps; output in {out}", flush=True)
        else:
            print(f"parlbm run {scene.name}: {p.shape[0]}x{p.shape[1]}x{p.shape[2]} cells on {comm.Get_size()} "
                  f"rank(s), grid {list(run.grid.dims)}, dx = {p.dx:g} m, dt = {p.dt:.4g} s, {p.steps} steps, "
                  f"tau = {p.tau:.4f}; output in {out}", flush=True)
    if scene.parallel.balance is not None and comm.Get_rank() == 0 and not args.quiet:
        print("warning: parallel.balance is accepted but dynamic load balancing is not implemented yet: "
              "the slabs keep their initial equal split", file=sys.stderr, flush=True)
    run.run(args.steps)
    stop.uninstall()
    if run.stop_reason is not None:
        if comm.Get_rank() == 0:
            how = f"wall time limit ({args.wall_time:g} s)" if run.stop_reason == "wall time" else run.stop_reason
            print(f"stopped by {how} at step {run.sim.step}: checkpoint {run.last_checkpoint[1]}", flush=True)
        return 0
    if comm.Get_rank() == 0 and not args.quiet:
        print(f"done: {run.sim.step} steps, output in {out}", flush=True)
    return 0
