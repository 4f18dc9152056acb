"""A run is composed of phases, each chosen by the scene, and its time step is the ordered
list of the phases' pieces of work.

Phases (in this order): fluid (`[fluid]`), rheology / LES (a non-Newtonian fluid or
`fluid.les`), free surface (gas in the domain), granular (`[particles]`), and a slot for the
fluid-particle coupling. A phase that the scene does not need is not built, so it allocates
nothing and runs nothing. Each phase owns, in one place:

- its arrays and kernels (the numerical objects: parlbm.fluid.Fluid, parlbm.rheology.LocalTau,
  parlbm.freesurface.FreeSurface, parlbm.dem.Granular);
- its pieces of the time step (`pieces()`: {slot: [Piece]}), each a named piece of work with
  the halo exchanges that must follow it, written next to the work that made those ghosts
  stale; the run times every named piece (the table of where the time went, which the load
  balancer's cost model reads);
- its series columns (`columns`, `series()`), snapshot fields (`fields()`, `particles()`)
  and checkpoint entries (`state()`, `load_state()`, `restored()`): the registry that output,
  restart and the load balancer read through the Run;
- the objects holding its arrays (`roots()`: Run.memory counts what each phase allocated).

The slots order the pieces of all phases: within a slot, pieces run in phase order. Adding a
phase adds its pieces to the slots; nothing else branches on it.
"""
from __future__ import annotations

import math
import time as _time

import numpy as np

from parlbm import boundaries
from parlbm.timing import Laps

# The order of a time step. A piece goes into the slot where its inputs are ready:
SLOTS = (
    "map",           # coupling: particles onto the lattice (cells covered / uncovered, links)
    "pre-collide",   # free surface: interface mass exchange, gas slots the stream-collide pulls
    "collide",       # fluid: stream-collide of the fluid runs (copy parity -> 1 - parity)
    "post-collide",  # free surface: the interface cells the runs do not take
    "swap",          # fluid: the written copy becomes the current one
    "surface",       # free surface: cell conversions, flags, runs
    "boundaries",    # fluid: population halo, wall links (then coupling: moving links)
    "forces",        # coupling: hydrodynamic force and torque on the particles
    "particles",     # granular: DEM step(s)
    "checks",        # fluid: NaN / runaway check
)


class Piece:
    """A named piece of work of a time step, and the halo exchanges (objects with start() and
    finish(), e.g. HaloExchange; started together, then finished) that must follow it. `name` None: not timed on its own
    (its time is left out of the table: trivial work, or a phase with its own timers)."""

    __slots__ = ("name", "work", "exchanges")

    def __init__(self, name, work=None, exchanges=()):
        self.name, self.work, self.exchanges = name, work, tuple(exchanges)


class TimeStep:
    """The ordered pieces of the phases; `advance()` runs them once and times each named piece
    into `laps`, and the time spent in the halo exchanges (waiting for neighbours, packing)
    into `exchange_seconds`: a rank's work is the rest (the imbalance column). Collective when
    a piece is (halo exchanges)."""

    def __init__(self, phases, laps=None):
        self.laps = laps if laps is not None else Laps()
        self.exchange_seconds = 0.0
        by_slot = [ph.pieces() for ph in phases]
        unknown = {s for d in by_slot for s in d} - set(SLOTS)
        if unknown:
            raise ValueError(f"unknown time-step slots {sorted(unknown)}; the slots are {SLOTS}")
        self.pieces = [pc for slot in SLOTS for d in by_slot for pc in d.get(slot, ())]

    def advance(self):
        laps = self.laps
        laps.begin()
        for pc in self.pieces:
            if pc.work is not None:
                pc.work()
            if pc.exchanges:
                t = _time.perf_counter()
                for h in pc.exchanges:
                    h.start()
                for h in pc.exchanges:
                    h.finish()
                self.exchange_seconds += _time.perf_counter() - t
            if pc.name is None:
                laps.skip()
            else:
                laps.lap(pc.name)

    def names(self):
        return [pc.name for pc in self.pieces if pc.name is not None]


def owned_bytes(objects, seen_buf=None) -> int:
    """Bytes of the numpy arrays reachable from `objects` through attributes of project
    objects (parlbm, decomposition), lists, tuples and dicts; every buffer counted once
    (views share their base), and none already in `seen_buf` (a set of buffer ids, updated).
    What a phase has allocated, for the memory report."""
    seen_obj = set()
    seen_buf = set() if seen_buf is None else seen_buf
    total = 0

    def base_of(a):
        while isinstance(a.base, np.ndarray):
            a = a.base
        return a

    def visit(v, depth):
        nonlocal total
        if isinstance(v, np.ndarray):
            b = base_of(v)
            if id(b) not in seen_buf:
                seen_buf.add(id(b))
                total += b.nbytes
            return
        if depth <= 0 or id(v) in seen_obj:
            return
        if isinstance(v, (list, tuple)):
            seen_obj.add(id(v))
            for x in v:
                visit(x, depth - 1)
        elif isinstance(v, dict):
            seen_obj.add(id(v))
            for x in v.values():
                visit(x, depth - 1)
        elif type(v).__module__.split(".")[0] in ("parlbm", "decomposition") and hasattr(v, "__dict__"):
            seen_obj.add(id(v))
            for x in vars(v).values():
                visit(x, depth - 1)

    for o in objects:
        visit(o, 6)
    return total


class Phase:
    """The parts a phase may give; the defaults give nothing."""

    name = "phase"
    columns: tuple = ()  # series.csv columns of this phase, in order

    def pieces(self) -> dict:
        return {}

    def series(self, interval) -> dict:
        """This phase's series values (SI). `interval`: (steps, wall seconds) since the previous
        row. Collective."""
        return {}

    def fields(self) -> dict:
        """{snapshot field name: callable returning this rank's interior block (SI)}."""
        return {}

    def particles(self):
        """(particles, components) of the snapshot, or None. Local."""
        return None

    def obstacle_forces(self):
        """Force (N) of this phase on each named obstacle, (n obstacles, 3), or None. Collective."""
        return None

    def particle_count(self) -> int:
        return 0

    def state(self) -> dict:
        """Checkpoint entries {name: (kind, data)} (parlbm.checkpoint). Local."""
        return {}

    def load_state(self, state):
        """Put back this phase's entries of `state`. Collective."""

    def restored(self):
        """After every phase loaded its state: re-derive ghosts, lists and links. Collective."""

    def kernels(self):
        """(shape-specific generated kernels, shape-independent kernels), for the compile notice."""
        return [], []

    def timers(self) -> dict:
        """Seconds of this phase's own timers (pieces timed inside the phase), by name. Local."""
        return {}

    def info(self) -> dict:
        """Entries of run.json."""
        return {}

    def roots(self) -> tuple:
        """The objects holding this phase's arrays (Run.memory walks them). Local."""
        return ()


class FluidPhase(Phase):
    """The lattice-Boltzmann fluid: populations, walls and obstacles (parlbm.fluid.Fluid)."""

    name = "fluid"
    columns = ("fluid_mass", "boundary_mass_in", "kinetic_energy", "max_velocity", "front_position_x",
               "tau_clipped_fraction", "mlups")
    U_RUNAWAY = 0.4   # lattice speed beyond which a run is declared unstable (Mach ~0.7)
    CHECK_EVERY = 100  # steps between NaN / runaway checks

    def __init__(self, run):
        from parlbm.fluid import Fluid
        from parlbm.rheology import Rheology

        scene, p, sub = run.scene, run.units, run.sub
        self.run = run
        self.table = boundaries.BoundaryTable(scene, p)
        flag, bid = boundaries.build_flags(scene, p, sub)
        dtype = np.float32 if scene.numerics.precision == "float32" else np.float64
        rheology = Rheology.from_scene(scene.fluid, p)  # None: constant tau, no cost
        self.fluid = Fluid(sub, flag, bid, self.table, p.tau, scene.fluid.collision, p.gravity_lattice, dtype,
                           scene.fluid.trt_magic, rheology)
        self.surface = None  # the free-surface phase, when there is one

    def start(self):
        """Initial populations at rest (hydrostatic); a free surface initialises its own. Collective."""
        if self.surface is None:
            self.fluid.initialise(rho=self._hydrostatic_rho())

    def _hydrostatic_rho(self):
        """rho = exp(3 g.x) along non-periodic axes (lattice units, mean about 1): starts at rest."""
        run = self.run
        g = np.array(run.units.gravity_lattice)
        raw = run.sub.global_indices(wrapped=True)
        phi = 0.0
        for a in range(3):
            if run.grid.periodic[a] or g[a] == 0:
                continue
            x = raw[a] + 0.5 - run.grid.global_shape[a] / 2
            shape = [1, 1, 1]
            shape[a] = -1
            phi = phi + 3.0 * g[a] * x.reshape(shape)
        return np.exp(phi) * np.ones(run.sub.ghosted_shape)

    # -- time step -----------------------------------------------------------------------
    def pieces(self):
        fl = self.fluid
        return {"collide": [Piece(fl.LAP_COLLIDE, fl.collide_runs)],
                "swap": [Piece(None, fl.swap)],
                # the population halo of the new copy (the Fluid exchanges its current copy),
                # then the wall links' slots
                "boundaries": [Piece(fl.LAP_PREPARE, None, (fl,)), Piece(fl.LAP_PREPARE, fl.fill_walls)],
                "checks": [Piece(None, self._check_now)]}

    def _check_now(self):
        if self.run.sim.step % self.CHECK_EVERY == self.CHECK_EVERY - 1:
            self.check_stability()

    def check_stability(self, moments=None):
        """Stop the run (InstabilityError on every rank) on NaN or runaway speed. Collective."""
        from parlbm.errors import InstabilityError

        run = self.run
        rho, u = moments if moments is not None else self.fluid.moments()
        speed = np.sqrt((u * u).sum(axis=-1))
        bad = ~np.isfinite(rho) | ~np.isfinite(speed) | (speed > self.U_RUNAWAY)
        info = None
        if bad.any():
            i, j, k = (int(v) for v in np.argwhere(bad)[0])
            gi = [i + int(run.sub.start[0]), j + int(run.sub.start[1]), k + int(run.sub.start[2])]
            x = [(g + 0.5) * run.units.dx for g in gi]
            step = run.sim.step + 1
            info = (f"instability at step {step} (t = {run.units.time_si(step):.6g} s): "
                    f"cell {tuple(gi)} at ({x[0]:.4g}, {x[1]:.4g}, {x[2]:.4g}) m has rho = {rho[i, j, k]:.6g}, "
                    f"|u| = {speed[i, j, k]:.6g} (lattice; limit {self.U_RUNAWAY}): lower dt or increase the viscosity")
        infos = run.comm.allgather(info)
        first = next((m for m in infos if m is not None), None)
        if first is not None:
            raise InstabilityError(first)

    # -- what the run reads ----------------------------------------------------------------
    def active_cells(self) -> int:
        """Cells the stream-collide updates on this rank (fluid and interface). Local."""
        fl = self.fluid
        return fl.fluid_cells + (len(self.surface.fs.icells) if self.surface is not None else 0)

    def fill(self):
        """Liquid fraction of the interior cells (fluid 1, interface m/rho, gas and solid 0)."""
        if self.surface is not None:
            return self.surface.fs.fill()
        return (self.fluid.flag[1:-1, 1:-1, 1:-1] == boundaries.FLUID).astype(np.float64)

    def liquid_mass(self):
        """Liquid mass of the whole run in lattice units (fluid populations + interface mass),
        the same on any decomposition. Collective."""
        from parlbm.diagnostics import cell_liquid_mass, exact_sum

        fl = self.fluid
        mass = self.surface.fs.flat["mass"] if self.surface is not None else np.zeros(1)
        out = np.zeros(tuple(int(v) for v in self.run.sub.shape))
        cell_liquid_mass(fl.F, fl.parity * 19 * fl.G, fl.G, np.array(fl.shape), fl.flag.ravel(order="K"), mass, out)
        return exact_sum(self.run.comm, out)

    def clipped_fraction(self):
        """Fraction of the active cells whose relaxation time was clipped in the last step. Collective."""
        comm = self.run.comm
        n = self.fluid.clipped_cells() + (self.surface.fs.clipped_cells() if self.surface is not None else 0)
        total = comm.allreduce(self.active_cells())
        return comm.allreduce(n) / total if total else 0.0

    def shear_rate(self):
        """Shear rate (1/s) of the interior cells from the non-equilibrium stress. Local."""
        from parlbm.rheology import shear_rate

        fl, p = self.fluid, self.run.units
        tau = fl.tau_field if fl.rheology is not None else np.full(fl.G, fl.tau)
        out = np.zeros(tuple(int(s) for s in self.run.sub.shape))
        shear_rate(fl.F, fl.parity * 19 * fl.G, np.array(fl.shape), *fl.g, fl.flag, boundaries.FLUID, tau, out)
        return out / p.dt

    def series(self, interval):
        from parlbm.diagnostics import exact_sum

        run = self.run
        p, comm = run.units, run.comm
        rho, u = self.fluid.moments()
        self.check_stability((rho, u))
        flag = self.fluid.flag[1:-1, 1:-1, 1:-1]
        fluid = (flag == boundaries.FLUID) | (flag == boundaries.INTERFACE)
        fill = self.fill()
        cell_mass = p.density * p.dx**3
        u2 = (u * u).sum(axis=-1)
        # the liquid's: an interface cell holds fill * rho of it (a splash of nearly empty
        # cells counted at full density overstated a drop's energy by 29%)
        ke = exact_sum(comm, 0.5 * (fill * rho * u2)[fluid]) * cell_mass * (p.dx / p.dt) ** 2
        umax = comm.allreduce(float(np.sqrt(u2.max())) if u2.size else 0.0, op=_max())
        xs = np.nonzero((fill >= 0.5).any(axis=(1, 2)))[0]
        front_local = (int(xs.max()) + int(run.sub.start[0]) + 1) * p.dx if xs.size else -math.inf
        front = comm.allreduce(front_local, op=_max())
        steps, wall = interval
        return {"fluid_mass": self.liquid_mass() * cell_mass,
                "boundary_mass_in": self.fluid.boundary_inflow_global(comm) * cell_mass, "kinetic_energy": ke,
                "max_velocity": p.velocity_si(umax), "front_position_x": front if math.isfinite(front) else "",
                "tau_clipped_fraction": self.clipped_fraction(),
                "mlups": steps * run.count_work() / wall / 1e6 if steps else 0.0}

    def obstacle_forces(self):
        forces = self.fluid.obstacle_forces_global(self.run.comm)
        return np.array([self.run.units.force_si(f) for f in forces]).reshape(-1, 3)

    def fields(self):
        p = self.run.units
        fl = self.fluid
        cache = {}

        def moments():
            if "m" not in cache:
                cache["m"] = fl.moments()
            return cache["m"]

        def wet():
            flag = fl.flag[1:-1, 1:-1, 1:-1]
            return (flag == boundaries.FLUID) | (flag == boundaries.INTERFACE)

        return {
            "fill": self.fill,
            "flag": lambda: fl.flag[1:-1, 1:-1, 1:-1].copy(),
            "velocity": lambda: np.asarray(p.velocity_si(moments()[1])) * wet()[..., None],
            "density": lambda: np.where(wet(), moments()[0] * p.density, 0.0),
            "pressure": lambda: np.where(wet(), p.pressure_si(moments()[0]), 0.0),
            # apparent viscosity (Pa s) from the local relaxation time
            "viscosity": lambda: np.where(wet(), (fl.tau_interior() - 0.5) / 3.0 * p.dx**2 / p.dt
                                          * moments()[0] * p.density, 0.0),
            "shear_rate": lambda: self.shear_rate() * wet(),
        }

    def state(self):
        f, run = self.fluid, self.run
        st = {"fluid/f": ("field", f.copy(f.parity)[:, 1:-1, 1:-1, 1:-1])}
        if self.table.has_open_faces():  # the mass budget of scenes with open faces (one row per rank)
            # the exact fixed-point integer (Fluid.boundary_inflow) as two int64 words
            st["fluid/boundary_inflow"] = ("particles", {"id": np.array([run.comm.Get_rank()]),
                                                         "inflow_hi": np.array([f.boundary_inflow >> 62], np.int64),
                                                         "inflow_lo": np.array([f.boundary_inflow & (2**62 - 1)],
                                                                               np.int64)})
        return st

    def load_state(self, state):
        f = self.fluid
        f.copy(f.parity)[:, 1:-1, 1:-1, 1:-1] = state["fluid/f"][1]
        if "fluid/boundary_inflow" in state:  # the total goes to rank 0
            rec = state["fluid/boundary_inflow"][1]
            total = sum((int(h) << 62) + int(lo) for h, lo in zip(rec["inflow_hi"], rec["inflow_lo"]))
            f.boundary_inflow = total if self.run.comm.Get_rank() == 0 else 0

    def restored(self):
        self.fluid.prepare()

    def kernels(self):
        from parlbm.kernels import boundary as kb

        return list(self.fluid.kernels), [kb.fill_links, kb.pull_moments]

    def info(self):
        p = self.run.units
        return {"lattice": p.to_dict(), "tau": p.tau, "omega": [self.fluid.omp, self.fluid.omm]}

    def roots(self):
        return (self.fluid, self.table)


class RheologyPhase(Phase):
    """A local relaxation time (non-Newtonian rheology or LES, parlbm.rheology.LocalTau): solved
    inside the fluid's stream-collide kernel, so it adds no piece of its own; it owns the tau
    field (checkpointed: the Newton start of the next step) and the clipped counts."""

    name = "rheology"

    def __init__(self, fluid_phase):
        self.fluid = fluid_phase.fluid
        self.relax = self.fluid.relax

    def state(self):
        f = self.fluid
        return {"fluid/tau": ("field", f.tau_field.reshape(f.shape, order="F")[1:-1, 1:-1, 1:-1])}

    def load_state(self, state):
        f = self.fluid
        f.tau_field.reshape(f.shape, order="F")[1:-1, 1:-1, 1:-1] = state["fluid/tau"][1]

    def roots(self):
        return (self.relax,)


class FreeSurfacePhase(Phase):
    """Free surface by mass tracking (parlbm.freesurface.FreeSurface) on top of the fluid."""

    name = "free surface"

    def __init__(self, fluid_phase, run, fill):
        """`fill`: the scene's initial liquid fraction of the ghosted block."""
        from parlbm.freesurface import FreeSurface

        self.fs = fs = FreeSurface(fluid_phase.fluid)
        fluid_phase.surface = self
        scene, p, sub = run.scene, run.units, run.sub
        depth = boundaries.liquid_depth(scene, p, sub)
        rho0 = np.exp(3.0 * float(np.linalg.norm(p.gravity_lattice)) * depth)
        fs.initialise(fill, rho0)

    def pieces(self):
        fs = self.fs
        conv = "free surface: conversions"
        post = []
        if fs.h_tau is not None:  # with a rheology: the ghosts' tau of this step, for the interface cells' mean
            post.append(Piece("rheology: tau halo exchange", None, (fs.h_tau,)))
        post.append(Piece("free surface: interface stream-collide", fs.collide_interface))
        return {"pre-collide": [Piece("free surface: interface exchange", fs.exchange_interface)],
                "post-collide": post,
                "surface": [Piece(conv, fs.mark, ((fs.h_mom,) if fs.needs_mom else ()) + (fs.h_flag,)),
                            Piece(conv, fs.close_after_filling, (fs.h_flag,)),
                            Piece(conv, fs.close_after_emptying, (fs.h_flag,)),
                            Piece(conv, fs.excess_shares, (fs.h_share,)),
                            Piece(conv, fs.gather_shares),
                            Piece("free surface: flag, mass, fill halo exchange", None,
                                  (fs.h_flag, fs.h_mass, fs.h_phi)),
                            Piece("free surface: runs and interface lists", fs.rebuild)]}

    def state(self):
        fs = self.fs
        return {"fluid/flag": ("field", fs.fl.flag[1:-1, 1:-1, 1:-1]),  # flags change with the free surface
                "freesurface/mass": ("field", fs.mass[1:-1, 1:-1, 1:-1]),
                "freesurface/phi": ("field", fs.phi[1:-1, 1:-1, 1:-1])}

    def load_state(self, state):
        fs = self.fs
        fl = fs.fl
        fl.flag[1:-1, 1:-1, 1:-1] = state["fluid/flag"][1]
        fs.mass[1:-1, 1:-1, 1:-1] = state["freesurface/mass"][1]
        fs.phi[1:-1, 1:-1, 1:-1] = state["freesurface/phi"][1]
        fs.h_full[fl.parity].exchange()
        for h in (fs.h_flag, fs.h_mass, fs.h_phi):
            h.exchange()
        fs.rebuild()

    def kernels(self):
        from parlbm.kernels import freesurface as kf

        return [], [kf.interface_exchange_collide, kf.interface_exchange, kf.runs_and_interface]

    def roots(self):
        return (self.fs,)  # the fluid's arrays it refers to are the fluid phase's


class GranularPhase(Phase):
    """Rigid spheres and clumps by DEM (parlbm.dem.Granular). Without a fluid it sets the clock
    (one DEM step per run step) and the flag field shows the obstacles."""

    name = "granular"
    columns = ("particle_kinetic_energy", "contact_count", "particles_removed")

    def __init__(self, run):
        from parlbm.dem import Granular

        self.run = run
        self.granular = Granular(run.scene, run.comm, run.grid)
        self.count = self.granular.diagnostics()["particle_count"]  # updated at each series row
        self._flag = None

    def pieces(self):
        # DEM books its own timers (neighbour, forces, integration, communication)
        return {"particles": [Piece(None, self.granular.step)]}

    def series(self, interval):
        g = self.granular
        row = g.diagnostics()
        self.count = row.pop("particle_count")
        row["particles_removed"] = g.particles_removed()
        return row

    def particle_count(self):
        return self.count

    def obstacle_forces(self):
        return self.granular.obstacle_forces()  # N, the grains' force on each obstacle

    def particles(self):
        g, out = self.granular, self.run.scene.output
        if not out.particles:
            return None
        # clumps in the scene: their component spheres too
        return g.snapshot_particles(), (g.snapshot_components() if len(g.shapes) > 1 else None)

    def dry_flag(self):
        """Without a fluid the flag field shows the obstacles (3) in the empty space (0)."""
        if self._flag is None:
            run = self.run
            flag, _ = boundaries.build_flags(run.scene, run.units, run.sub)
            inner = flag[1:-1, 1:-1, 1:-1]
            self._flag = np.where(inner == boundaries.SOLID, inner, boundaries.GAS).astype(np.uint8)
        return self._flag

    def state(self):
        st = self.granular.state()
        rec = st["particles"]
        return {"dem/particles": ("particles", {k: rec[k] for k in rec.dtype.names}),
                "dem/clock": ("global", np.array([st["step"], st["time"], st["dt"], float(st["primed"])]))}

    def load_state(self, state):
        g = self.granular
        cols = state["dem/particles"][1]
        rec = np.empty(len(cols["id"]), dtype=g.store.record_dtype)
        for k in rec.dtype.names:
            rec[k] = cols[k]
        step, t, dt, primed = state["dem/clock"][1]
        g.load_state({"particles": rec, "step": int(step), "time": float(t), "dt": float(dt), "primed": bool(primed)})

    def kernels(self):
        from parlbm.kernels import dem as K

        return [], [K.gear_predict, K.gear_correct]

    def timers(self):
        return {f"dem: {k}": v for k, v in self.granular.timers.items()}

    def info(self):
        return {"dem_dt": self.granular.dt}

    def roots(self):
        return (self.granular,)


NOTHING_TO_SIMULATE = "the scene has neither [fluid] nor [particles]: nothing to simulate"


def unsupported(scene):
    """Why this build cannot run `scene` (a UserError), or None: the combinations of phases
    that do not exist yet. Not collective."""
    from parlbm.errors import UserError

    if scene.fluid is None and not scene.has_particles:
        return UserError(NOTHING_TO_SIMULATE)
    if scene.fluid is not None and scene.has_particles:
        return UserError("fluid-particle coupling is not available yet: a scene with [fluid] and [particles] "
                         "cannot run in this build")
    return None


def build(run):
    """The phases of `run.scene`, in time-step order. Collective."""
    scene = run.scene
    phases = []
    if scene.fluid is not None:
        fluid = FluidPhase(run)
        phases.append(fluid)
        if fluid.fluid.rheology is not None:
            phases.append(RheologyPhase(fluid))
        fill = boundaries.fill_fraction(scene, run.units, run.sub)
        if _has_gas(run, fluid.fluid, fill):  # a fully filled scene pays nothing for a free surface
            phases.append(FreeSurfacePhase(fluid, run, fill))
        fluid.start()
    if scene.has_particles:
        phases.append(GranularPhase(run))
    # coupling: a phase of its own between the fluid's and the granular pieces (slots "map",
    # "boundaries" and "forces"); a scene with [fluid] and [particles] is refused until then
    return phases


def _has_gas(run, fluid, fill):
    from mpi4py import MPI

    inner = (fluid.flag != boundaries.SOLID)[1:-1, 1:-1, 1:-1]
    return bool(run.comm.allreduce(bool((fill[1:-1, 1:-1, 1:-1][inner] < 1.0).any()), op=MPI.LOR))


def _max():
    from mpi4py import MPI

    return MPI.MAX
