"""`parlbm run`: a scene becomes a distributed simulation with its output writers.

`build(scene, comm, out_dir)` is the Python entry point (tests use it); `main_run(args)`
is the command line one. Everything here is collective over `comm`.
"""
from __future__ import annotations

import contextlib
import math
import os
import sys
import time as _time

import numpy as np

from decomposition.cartesian import ProcessGrid, Subdomain
from parlbm import phases
from parlbm.errors import StabilityError, UserError
from parlbm.phases import FluidPhase
from parlbm.simulation import Schedule, Simulation
from parlbm.units import LatticeParams, assess

SERIES_HEAD = ["time", "step"]
SERIES_TAIL = ["particle_count", "imbalance", "wall_seconds"]
ALL_FIELDS = ("fill", "flag", "velocity", "density", "pressure", "viscosity", "shear_rate")
U_RUNAWAY = FluidPhase.U_RUNAWAY
CHECK_EVERY = FluidPhase.CHECK_EVERY


class Run:
    """A scene set up on this rank: grid, subdomain, the scene's phases (parlbm.phases), the
    time step they compose, writers, simulation.

    The phases are the registry: series columns, snapshot fields, checkpoint entries, timers
    and memory are the union of theirs. `fluid`, `fs`, `rheology` and `granular` are the
    numerical objects of the phases present (None when the scene has no such phase)."""

    # Checkpoint/restart and stopping (parlbm.checkpoint).
    schedules: dict = {}        # name -> Schedule of the output callbacks (their state is checkpointed)
    last_checkpoint = None      # (step, path) of the newest checkpoint written or read
    checkpoint_seconds = None   # wall seconds the last checkpoint took
    stop_request = None         # checkpoint.StopRequest while signals / the wall time are watched
    stop_reason = None          # why the run stopped early: "SIGTERM", "SIGUSR1" or "wall time"

    def __init__(self, scene, comm, out_dir=None, progress=True, cuts=None):
        """`cuts`: the process grid's per-axis cut positions (decomposition.cartesian.ProcessGrid;
        default: the equal split)."""
        refusal = unsupported(scene)
        if refusal is not None:
            raise refusal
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
        import numba

        from decomposition.halo import set_wait_policy
        from parlbm.balancer import grid_for, initial_cuts

        set_wait_policy(comm, numba.get_num_threads())  # poll without naps when the ranks have cores of their own
        dims, zcap = grid_for(scene, comm.Get_size(), p.shape, cuts)
        if cuts is None and scene.parallel.balance is not None:
            # balanced from the first step: the cuts of the fallback cost of the initial fill
            cuts = initial_cuts(scene, comm, p, dims, zcap)
        self.grid = ProcessGrid(comm, p.shape, scene.domain.periodic, dims, cuts, z_capacity=zcap)
        self.sub = Subdomain(self.grid)
        self.sim = None
        self._build_phases()
        self.compute_seconds = 0.0
        self.particle_count = sum(ph.particle_count() for ph in self.phases)  # updated at each series row
        self.active_cells = 0
        if self.fluid is not None:
            dt, steps, unit = p.dt, p.steps, "MLUPS"
            self.active_cells = int(comm.allreduce(self._active_cells()))
            work = lambda: self.active_cells  # noqa: E731
        else:  # dry granular: the clock steps at the DEM time step
            dt = self.granular.dt
            steps, unit = max(1, math.ceil(scene.time.end / dt - 1e-9)), "particle-steps/s"
            work = lambda: self.particle_count  # noqa: E731
        self.sim = Simulation(comm, dt, self._advance, steps, cells=work, progress=progress, unit=unit,
                              before_first=self._compile_notice)
        self._last_series = (0, _time.perf_counter(), 0.0)
        if out_dir is not None:
            self._setup_output()

    @property
    def fluid_phase(self):
        """The fluid phase, or None (a property: the checkpoint coverage test walks the Run's
        attributes and finds the numerical objects under their own names)."""
        return next((ph for ph in self.phases if isinstance(ph, FluidPhase)), None)

    # -- physics -------------------------------------------------------------------------
    def _build_phases(self, laps=None, restoring=None, buffer=None, links=None):
        """The scene's phases on the current grid and subdomain, and the time step they
        compose (timed into `laps`, new ones by default); `restoring`, `buffer`, `links`: see
        phases.build. Collective."""
        self.phases = phases.build(self, restoring, buffer, links)
        by = {type(ph).__name__: ph for ph in self.phases}
        self.fluid = by["FluidPhase"].fluid if "FluidPhase" in by else None
        self.rheology = self.fluid.rheology if self.fluid is not None else None
        self.fs = by["FreeSurfacePhase"].fs if "FreeSurfacePhase" in by else None
        self.granular = by["GranularPhase"].granular if "GranularPhase" in by else None
        self.timestep = phases.TimeStep(self.phases, laps)

    def _advance(self):
        """One step; `compute_seconds` books this rank's work, the time in halo exchanges and
        the DEM's particle exchanges (waiting for the neighbours) left out. The first steps after a re-split (which load
        or compile the kernels of the new block shape) are booked in `resplit_seconds`
        instead, and counted in `excluded_steps`."""
        t, ex, dem = _time.perf_counter(), self.timestep.exchange_seconds, self._dem_communication()
        self.timestep.advance()
        if self._exclude_next:
            self._exclude_next -= 1
            self.first_step_seconds += _time.perf_counter() - t
            self.resplit_seconds += _time.perf_counter() - t
            self.excluded_steps += 1
            return
        self.compute_seconds += (_time.perf_counter() - t - (self.timestep.exchange_seconds - ex)
                                 - (self._dem_communication() - dem))

    def _dem_communication(self):
        """Seconds the DEM spent in its particle exchanges (migration and ghosts: mostly waiting
        for the neighbours when the load is uneven), left out of the work like the halo
        exchanges."""
        return self.granular.timers["communication"] if self.granular is not None else 0.0

    # -- re-split (parlbm.balancer) ------------------------------------------------------
    # The first two steps after a re-split run the two generated stream-collide kernels (one
    # per population copy) of the new block shape for the first time: numba loads them from
    # its disk cache or compiles them (seconds). They are left out of the work.
    EXCLUDED_AFTER_RESPLIT = 2
    _exclude_next = 0       # steps still to leave out of compute_seconds
    resplit_seconds = 0.0   # wall seconds of the re-splits on this rank (the steps left out included)
    excluded_steps = 0      # steps left out of compute_seconds
    first_step_seconds = 0.0  # wall seconds of the steps left out after the last re-split
    rebalance_count = 0     # re-splits done
    CHECKPOINT_COVERAGE = {"_exclude_next": "timing only (the first steps after a re-split)",
                           "resplit_seconds": "timing only", "excluded_steps": "timing only",
                           "first_step_seconds": "timing only",
                           "rebalance_count": "bookkeeping of this process (series column)"}

    def resplit(self, cuts):
        """Move the run onto the process grid with per-axis `cuts` (same dims), in memory:
        every registered state entry goes to its new owner with MPI
        (decomposition.redistribute), the phases are built on the new blocks and load it, and
        re-derive their ghosts, lists and links (load_state + restored). The clock, the
        schedules, the writers and the timers go on. Returns the wall seconds it took (the
        largest over the ranks). The arrays it makes get small pages (_small_pages).
        Collective."""
        comm = self.comm
        comm.Barrier()
        t0 = _time.perf_counter()
        with _small_pages():
            self._resplit(cuts)
        self._exclude_next = self.EXCLUDED_AFTER_RESPLIT
        self.first_step_seconds = 0.0
        self.rebalance_count += 1
        seconds = _time.perf_counter() - t0
        self.resplit_seconds += seconds
        return comm.allreduce(seconds, op=_max())

    def _resplit(self, cuts):
        from decomposition.migration import Migrator
        from decomposition.redistribute import redistribute, shift_planes
        from parlbm.fluid import Fluid
        from parlbm.lattice import Q

        comm = self.comm
        old = self.grid
        new = ProcessGrid(comm, old.global_shape, old.periodic, old.dims, cuts, z_capacity=old.z_capacity)
        owners = Migrator(new, self.scene.domain.dx).owners if self.granular is not None else None
        state = self.state()
        buffer = self.fluid.buffer if self.fluid is not None else None
        me = comm.Get_rank()
        was, now = old.extent(old.coords_of(me)), new.extent(new.coords_of(me))
        # the wall links of the planes this rank keeps (boundaries.Links' `reuse`)
        links = ((self.fluid.links, int(now[2][0]) - int(was[2][0]))
                 if self.fluid is not None and list(was[:2]) == list(now[:2]) else None)
        in_place = self._moves_in_place(new)
        if in_place:  # the populations move within their buffer; the new blocks take it
            fl = self.fluid
            del state["fluid/f"]
            parity, plane = fl.parity, fl.shape[0] * fl.shape[1]
            # the new block's populations at their offset in the buffer (Fluid.z_offset): the
            # planes this rank keeps stay where they are
            at = Fluid.z_offset(Subdomain(new))
            shift_planes(comm, fl.buffer, fl.offset + parity * Q * fl.GS, fl.offset + (1 - parity) * Q * fl.GS, Q,
                         fl.GS, plane, [old.extent(old.coords_of(r))[2] for r in range(comm.Get_size())],
                         [new.extent(new.coords_of(r))[2] for r in range(comm.Get_size())],
                         new_base=at + parity * Q * fl.GS)
        state = redistribute(comm, state, old, new, owners)
        laps, exchange = self.timestep.laps, self.timestep.exchange_seconds
        dem_timers = dict(self.granular.timers) if self.granular is not None else None
        names = [ph.name for ph in self.phases]
        self.phases = self.timestep = self.fluid = self.rheology = self.fs = self.granular = None
        self.grid, self.sub = new, Subdomain(new)
        self._build_phases(laps, restoring=names, buffer=buffer, links=links)
        del links  # the last block's wall links: freed before the state is loaded
        if in_place:
            if self.fluid.buffer is not buffer or self.fluid.offset != at:
                raise RuntimeError("re-split: the new blocks did not take the population buffer")
            self.fluid.parity = parity
        self.timestep.exchange_seconds = exchange
        if dem_timers is not None:
            self.granular.timers.update(dem_timers)
        self.load_state(state)
        self.restored()
        if self.fluid is not None:
            self.active_cells = int(comm.allreduce(self._active_cells()))

    def _moves_in_place(self, new):
        """Whether a re-split onto grid `new` can move the populations within their buffer
        (decomposition.redistribute.shift_planes): only the z cuts move and the new blocks
        have the old copy stride (the z capacity) and dtype. The same on every rank. Local."""
        old, fl = self.grid, self.fluid
        if fl is None or old.z_capacity is None or list(old.cuts[:2]) != list(new.cuts[:2]):
            return False
        return Subdomain(new).copy_cells == fl.GS == fl.layout[2]

    def check_stability(self, moments=None):
        """Stop the run (InstabilityError on every rank) on NaN or runaway speed. Collective."""
        self.fluid_phase.check_stability(moments)

    def _compile_notice(self):
        """Rank 0, before the first step: say what the first step compiles (numba, on a cold
        kernel cache) and return what prints its time after that step; None when all is cached."""
        from parlbm.kernels.codegen import _cache_dir, on_disk

        generated = [k for ph in self.phases for k in ph.kernels()[0]]
        static = [k for ph in self.phases for k in ph.kernels()[1]]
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
        return self.fluid_phase.active_cells() if self.fluid_phase else 0

    def count_work(self):
        """Active cells of the whole run now; kept for the progress line. Collective."""
        self.active_cells = int(self.comm.allreduce(self._active_cells()))
        return self.active_cells

    def memory(self):
        """[(phase name, bytes it allocated on this rank)], in phase order (phases.memory_by_phase).
        Local."""
        return phases.memory_by_phase(self.phases)

    # -- diagnostics -----------------------------------------------------------------------
    def diagnostics(self):
        """One series row (SI units): the run's columns and every phase's. Collective. Sums
        are decomposition-independent."""
        comm = self.comm
        step0, wall0, comp0 = self._last_series
        now = _time.perf_counter()
        steps = self.sim.step - step0
        wall = max(now - wall0, 1e-12)
        comp = self.compute_seconds - comp0
        cmax = comm.allreduce(comp, op=_max())
        cmean = comm.allreduce(comp) / comm.Get_size()
        self._last_series = (self.sim.step, now, self.compute_seconds)
        row = {"time": self.sim.time, "step": self.sim.step}
        for ph in self.phases:
            row.update(ph.series((steps, wall)))
        self.particle_count = sum(ph.particle_count() for ph in self.phases)
        row.update({"particle_count": self.particle_count, "imbalance": cmax / cmean if cmean > 0 else 1.0,
                    "wall_seconds": now - self.sim.wall_start if self.sim.wall_start else 0.0})
        if self._balanced():
            row["rebalance_count"] = self.rebalance_count
        by_phase = [(ph, ph.obstacle_forces()) for ph in self.phases]
        forces = [f for _, f in by_phase if f is not None]
        total = sum(forces[1:], forces[0]) if forces else np.zeros((0, 3))
        grains = next((f for ph, f in by_phase if ph.name == "granular" and f is not None), None)
        for o, obst in enumerate(self.scene.obstacles):
            for a, ax in enumerate("xyz"):
                row[f"obstacle.{obst.name}.force_{ax}"] = float(total[o, a])
            if grains is not None and len(forces) > 1:  # the grains' contacts, a part of the total
                for a, ax in enumerate("xyz"):
                    row[f"obstacle.{obst.name}.grain_force_{ax}"] = float(grains[o, a])
        return row

    def obstacle_columns(self):
        """The obstacle force columns of series.csv: the total force (N) on each named obstacle
        and, with a fluid and grains, the grains' contact share of it."""
        both = self.scene.fluid is not None and self.scene.has_particles
        return [f"obstacle.{o.name}.{kind}_{a}" for o in self.scene.obstacles
                for kind in (("force", "grain_force") if both else ("force",)) for a in "xyz"]

    def series_columns(self):
        balance = ["rebalance_count"] if self._balanced() else []
        return SERIES_HEAD + [c for ph in self.phases for c in ph.columns] + SERIES_TAIL + balance

    def _balanced(self):
        """Whether the scene asks for load balancing on more than one rank (parlbm.balancer)."""
        return self.scene.parallel.balance is not None and self.comm.Get_size() > 1

    def clipped_fraction(self):
        """Fraction of the active cells whose relaxation time was clipped in the last step. Collective."""
        return self.fluid_phase.clipped_fraction() if self.fluid_phase else 0.0

    def shear_rate(self):
        return self.fluid_phase.shear_rate()

    def fill(self):
        return self.fluid_phase.fill()

    def liquid_mass(self):
        return self.fluid_phase.liquid_mass()

    def fields(self, names=ALL_FIELDS):
        """SI fields of this rank's interior block, by snapshot name (only those asked for). Local."""
        make = {}
        for ph in self.phases:
            make.update(ph.fields())
        return {n: make[n]() for n in names}

    # -- output ------------------------------------------------------------------------------
    def _setup_output(self):
        scene, comm = self.scene, self.comm
        info = {"scene": scene.raw, "ranks": comm.Get_size(), "process_grid": list(self.grid.dims)}
        for ph in self.phases:
            info.update(ph.info())
        if self.fluid is None:
            info.update({"dx": self.units.dx, "steps": self.sim.stop_step})
        self._open_output(info, self.series_columns())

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
        cols = series_columns + self.obstacle_columns()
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
        off = tuple(int(s) for s in self.sub.start)
        names = [n for n in self.scene.output.fields if n in ALL_FIELDS]
        if self.fluid is not None:
            f = self.fields(names)
            fields = {n: (f[n], off) for n in names}
        else:  # no fluid: only the flag field, showing the obstacles
            fields = {"flag": (self.phases[0].dry_flag(), off)} if "flag" in names else {}
        parts = comps = None
        for ph in self.phases:
            got = ph.particles()
            if got is not None:
                parts, comps = got
        self.snapshots.write(self.sim.step, self.sim.time, self.sim.dt, fields, particles=parts, components=comps)

    # -- checkpoint / restart (parlbm.checkpoint) -----------------------------------------------
    def state(self):
        """Checkpoint registry: {name: (kind, data)} of every phase, see parlbm.checkpoint. Local."""
        st = {}
        for ph in self.phases:
            st.update(ph.state())
        return st

    def load_state(self, state):
        """Put back what state() returned (from a checkpoint; any rank count). Collective; the
        caller then runs restored()."""
        for ph in self.phases:
            ph.load_state(state)

    def restored(self):
        """After load_state: each phase re-derives its ghosts, lists and links. Collective."""
        for ph in self.phases:
            ph.restored()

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
        secs = dict(self.timestep.laps.seconds)
        for ph in self.phases:
            secs.update(ph.timers())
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


GranularRun = Run  # a dry granular scene is a Run whose only phase is the granular one


NOTHING_TO_SIMULATE = phases.NOTHING_TO_SIMULATE


def unsupported(scene):
    """Why this build cannot run `scene` (a UserError), or None. `check` and `run` both ask,
    so they give the same verdict (parlbm.phases decides: it knows which phases exist). Not
    collective."""
    return phases.unsupported(scene)


def make_run(scene, comm, out_dir=None, progress=True):
    """The Run of a scene, made of its phases. Collective."""
    return Run(scene, comm, out_dir, progress)


@contextlib.contextmanager
def _small_pages():
    """numpy without its transparent-huge-page advice (numpy asks the kernel for huge pages
    for arrays of 4 MiB and more): where the kernel then compacts memory on a fault
    (transparent_hugepage/defrag "madvise", this VM's setting), the first touch of a re-split's
    new arrays cost 2-4 times the rest of the re-split and its first steps (2 ranks, dam break
    of `parlbm bench --only balance_on`: 0.17 -> 0.10 s per re-split, first steps included).
    The arrays made at the start keep the advice. Local."""
    try:
        from numpy._core.multiarray import _set_madvise_hugepage
    except ImportError:  # numpy < 2
        from numpy.core.multiarray import _set_madvise_hugepage
    before = _set_madvise_hugepage(False)
    try:
        yield
    finally:
        _set_madvise_hugepage(before)


def _max():
    from mpi4py import MPI

    return MPI.MAX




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
    balancer = None
    if scene.parallel.balance is not None:
        if comm.Get_size() > 1:
            from parlbm.balancer import Balancer

            # PARLBM_BALANCE_FORCE=1 (tests): re-split at every check whose cuts differ
            force = os.environ.get("PARLBM_BALANCE_FORCE", "") == "1"
            balancer = Balancer(run, force=force, log=not args.quiet).attach()
        elif comm.Get_rank() == 0 and not args.quiet:
            print("note: parallel.balance: one rank, nothing to balance", file=sys.stderr, flush=True)
    run.run(args.steps)
    stop.uninstall()
    if balancer is not None and comm.Get_rank() == 0 and not args.quiet:
        print(balancer.summary(), flush=True)
    if run.stop_reason is not None:
        if comm.Get_rank() == 0:
            how = f"wall time limit ({args.wall_time:g} s)" if run.stop_reason == "wall time" else run.stop_reason
            print(f"stopped by {how} at step {run.sim.step}: checkpoint {run.last_checkpoint[1]}", flush=True)
        return 0
    if comm.Get_rank() == 0 and not args.quiet:
        print(f"done: {run.sim.step} steps, output in {out}", flush=True)
    if scene.output.report and comm.Get_rank() == 0:  # output.report: the plots and summary of the run
        from parlbm.report import make_report

        res = make_report(out)
        if not args.quiet:
            print(f"report: {res['dir']}/summary.md and {len(res['plots'])} plot(s)", flush=True)
    return 0
