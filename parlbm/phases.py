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
import sys
import time as _time

import numpy as np

from parlbm import boundaries
from parlbm.timing import Laps

# The order of a time step. A piece goes into the slot where its inputs are ready:
# the coupling's map comes after the swap (it moves the fluid of the cells the particles cover
# and refills those they uncover in the copy just written) and before the population halo
# ("boundaries"): that one exchange takes the refilled cells to the neighbours' ghosts.
SLOTS = (
    "pre-collide",   # free surface: interface mass exchange, gas slots the stream-collide pulls
    "collide",       # fluid: stream-collide of the fluid runs (copy parity -> 1 - parity)
    "post-collide",  # free surface: the interface cells the runs do not take
    "swap",          # fluid: the written copy becomes the current one
    "map",           # coupling: particles onto the lattice (cells covered / uncovered, links, runs)
    "surface",       # free surface: cell conversions; the halo of their flags, mass and fill
    "halo",          # fluid: population halo (started with the exchanges just before it)
    "lists",         # free surface: runs and interface lists (the wall links' wetted cells)
    "boundaries",    # fluid: wall links (then coupling: moving links)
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
    a piece is (halo exchanges).

    A piece with exchanges and no work that follows a piece with exchanges joins them: all
    are started, then all finished (one wait for the neighbours instead of two; exchanges of
    different arrays do not depend on each other). Every exchange is a point where a rank
    waits for its neighbours, so fewer of them let the work of one stretch between two
    exchanges make up for another's: the load balancer equalises a rank's whole step, and a
    rank waits for whatever each stretch differs by. The joined time is booked under the
    first piece's name."""

    def __init__(self, phases, laps=None):
        self.laps = laps if laps is not None else Laps()
        self.exchange_seconds = 0.0
        by_slot = [ph.pieces() for ph in phases]
        unknown = {s for d in by_slot for s in d} - set(SLOTS)
        if unknown:
            raise ValueError(f"unknown time-step slots {sorted(unknown)}; the slots are {SLOTS}")
        self.pieces = [pc for slot in SLOTS for d in by_slot for pc in d.get(slot, ())]
        plan = []  # [work, exchanges, name]
        for pc in self.pieces:
            last = plan[-1] if plan else None
            if (pc.work is None and pc.exchanges and last is not None and last[1]
                    and not set(map(id, pc.exchanges)) & set(map(id, last[1]))):
                last[1] = last[1] + pc.exchanges
                if last[2] is None:
                    last[2] = pc.name
            else:
                plan.append([pc.work, pc.exchanges, pc.name])
        self._plan = [tuple(p) for p in plan]

    def advance(self):
        laps = self.laps
        laps.begin()
        for work, exchanges, name in self._plan:
            if work is not None:
                work()
            if exchanges:
                t = _time.perf_counter()
                for h in exchanges:
                    h.start()
                for h in exchanges:
                    h.finish()
                self.exchange_seconds += _time.perf_counter() - t
            if name is None:
                laps.skip()
            else:
                laps.lap(name)

    def exchange_points(self) -> int:
        """How many times a step waits for its neighbours (groups of exchanges)."""
        return sum(1 for _, exchanges, _ in self._plan if exchanges)

    def names(self):
        return [pc.name for pc in self.pieces if pc.name is not None]


def int_entry(rank, value, name) -> dict:
    """A checkpoint record of one rank's exact integer `value` (any size below 2^124) as two
    int64 words, columns id, NAME_hi and NAME_lo: value = hi 2^62 + lo."""
    return {"id": np.array([rank]), f"{name}_hi": np.array([value >> 62], np.int64),
            f"{name}_lo": np.array([value & (2**62 - 1)], np.int64)}


def int_total(rec, name) -> int:
    """The sum over the rows of an int_entry record (every rank's value)."""
    return sum((int(h) << 62) + int(lo) for h, lo in zip(rec[f"{name}_hi"], rec[f"{name}_lo"]))


def reachable_buffers(objects, barrier=frozenset()) -> dict:
    """{id: (bytes, direct)} of the numpy buffers reachable from `objects` through attributes
    of project objects (parlbm, decomposition), lists, tuples and dicts, without entering the
    objects whose id is in `barrier` (other phases' roots); a view counts as its base buffer,
    `direct` says whether the base itself was reached (not only views of it)."""
    seen_obj = set(barrier)
    found = {}

    def visit(v, depth):
        if isinstance(v, np.ndarray):
            direct = not isinstance(v.base, np.ndarray)
            while isinstance(v.base, np.ndarray):
                v = v.base
            found[id(v)] = (v.nbytes, direct or found.get(id(v), (0, False))[1])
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
        seen_obj.discard(id(o))
        visit(o, 8)
    return found


def memory_by_phase(phases) -> list:
    """[(phase name, bytes)] of what each phase allocated on this rank: the buffers reachable
    from its roots (not entering the other phases' roots). A buffer several phases reach is
    counted once: for the first that holds the array itself, else for the first that holds a
    view of it (the free surface holds views of the fluid's populations and flags; the fluid
    holds views of the runs the free surface builds). Local."""
    roots = [tuple(ph.roots()) for ph in phases]
    barrier = frozenset(id(o) for r in roots for o in r)
    owner, size, held = {}, {}, {}
    for i, r in enumerate(roots):
        for b, (n, direct) in reachable_buffers(r, barrier).items():
            if b not in owner or (direct and not held[b]):
                owner[b], size[b], held[b] = i, n, direct
    out = [0] * len(phases)
    for b, i in owner.items():
        out[i] += size[b]
    return [(ph.name, out[i]) for i, ph in enumerate(phases)]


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
        """The objects holding this phase's arrays (memory_by_phase walks them). Local."""
        return ()


class FluidPhase(Phase):
    """The lattice-Boltzmann fluid: populations, walls and obstacles (parlbm.fluid.Fluid)."""

    name = "fluid"
    columns = ("fluid_mass", "boundary_mass_in", "kinetic_energy", "max_velocity", "front_position_x",
               "tau_clipped_fraction", "mlups")
    U_RUNAWAY = 0.4   # lattice speed beyond which a run is declared unstable (Mach ~0.7)
    CHECK_EVERY = 100  # steps between NaN / runaway checks

    def __init__(self, run, buffer=None, links=None):
        """`buffer`, `links`: see parlbm.fluid.Fluid."""
        from parlbm.fluid import Fluid
        from parlbm.rheology import Rheology

        scene, p, sub = run.scene, run.units, run.sub
        self.run = run
        self.table = boundaries.BoundaryTable(scene, p)
        flag, bid = boundaries.build_flags(scene, p, sub)
        dtype = np.float32 if scene.numerics.precision == "float32" else np.float64
        rheology = Rheology.from_scene(scene.fluid, p)  # None: constant tau, no cost
        self.fluid = Fluid(sub, flag, bid, self.table, p.tau, scene.fluid.collision, p.gravity_lattice, dtype,
                           scene.fluid.trt_magic, rheology, buffer, links)
        self.surface = None  # the free-surface phase, when there is one
        self.clipping_warning = None  # said once per run (_clipping)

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
                "halo": [Piece(fl.LAP_PREPARE, None, (fl,))],
                "boundaries": [Piece(fl.LAP_PREPARE, fl.fill_walls)],
                "checks": [Piece(None, self._check_now)]}

    def _check_now(self):
        if self.run.sim.step % self.CHECK_EVERY == self.CHECK_EVERY - 1:
            self.check_stability()

    def check_stability(self, moments=None):
        """Stop the run (InstabilityError on every rank) on NaN or runaway speed. Collective."""
        from parlbm.errors import InstabilityError

        run = self.run
        info = None
        bad_cell = self._runaway_cell() if moments is None else self._runaway_cell_of(*moments)
        if bad_cell is not None:
            (i, j, k), r, sp = bad_cell
            gi = [i + int(run.sub.start[0]), j + int(run.sub.start[1]), k + int(run.sub.start[2])]
            x = [(g + 0.5) * run.units.dx for g in gi]
            step = run.sim.step + 1
            info = (f"instability at step {step} (t = {run.units.time_si(step):.6g} s): "
                    f"cell {tuple(gi)} at ({x[0]:.4g}, {x[1]:.4g}, {x[2]:.4g}) m has rho = {r:.6g}, "
                    f"|u| = {sp:.6g} (lattice; limit {self.U_RUNAWAY}): lower dt or increase the viscosity")
        infos = run.comm.allgather(info)
        first = next((m for m in infos if m is not None), None)
        if first is not None:
            raise InstabilityError(first)

    def _runaway_cell_of(self, rho, u):
        """((i, j, k) interior, rho, |u|) of the first cell (C order) of the moments `rho`, `u`
        that is not finite or faster than U_RUNAWAY, or None. Local."""
        speed = np.sqrt((u * u).sum(axis=-1))
        bad = ~np.isfinite(rho) | ~np.isfinite(speed) | (speed > self.U_RUNAWAY)
        if not bad.any():
            return None
        i, j, k = (int(v) for v in np.argwhere(bad)[0])
        return (i, j, k), float(rho[i, j, k]), float(speed[i, j, k])

    def _runaway_cell(self):
        """_runaway_cell_of the fluid's moments, from the populations without storing them
        (kernels.boundary.runaway_cells). Local."""
        from parlbm.kernels import boundary as kb
        from parlbm.lattice import Q

        fl = self.fluid
        nz = fl.shape[2]
        if getattr(self, "_check_buf", None) is None or self._check_buf[0].size != nz:
            self._check_buf = (np.full(nz, -1, np.int64), np.zeros(nz), np.zeros(nz))
        first, rho_at, speed_at = self._check_buf
        kb.runaway_cells(fl.F, fl.parity * Q * fl.GS, np.array(fl.shape), *fl.g, fl.flag, boundaries.FLUID,
                         self.U_RUNAWAY, first, rho_at, speed_at)
        inner = first[1:nz - 1]
        hit = np.flatnonzero(inner >= 0)
        if not hit.size:
            return None
        key = inner[hit]
        k = int(hit[np.argmin(key)])  # the smallest (i, j), then the smallest k: C order of (i, j, k)
        i, j = divmod(int(inner[k]), fl.shape[1] - 2)
        return (i, j, k), float(rho_at[k + 1]), float(speed_at[k + 1])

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
        cell_liquid_mass(fl.F, fl.parity * 19 * fl.GS, fl.GS, np.array(fl.shape), fl.flag.ravel(order="K"), mass, out)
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
        shear_rate(fl.F, fl.parity * 19 * fl.GS, np.array(fl.shape), *fl.g, fl.flag, boundaries.FLUID, tau, out)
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
                "tau_clipped_fraction": self._clipping(self.clipped_fraction()),
                "mlups": steps * run.count_work() / wall / 1e6 if steps else 0.0}

    CLIPPED_WARN = 0.25  # fraction of clipped cells above which a stiff plug may be too soft

    def _clipping(self, frac):
        """Warn once (rank 0, with the progress lines) when many cells are clipped at a tau_max
        that leaves unyielded regions a fluid less than 100 times more viscous than the flowing
        one: their speed is then off by about (nu_p / nu_max) (y0 / (h - y0))^2 (a Bingham
        channel three quarters plug: 63% at tau_max = 5, 2.6% at 500; tests/test_stability_extremes.py)."""
        rh = self.fluid.rheology
        if rh is None or frac <= self.CLIPPED_WARN or self.clipping_warning is not None:
            return frac
        ratio = (rh.tau_max - 0.5) / max(rh.tau0 - 0.5, 1e-12)
        if ratio >= 100.0:
            return frac
        self.clipping_warning = (
            f"{frac:.0%} of the liquid cells have their relaxation time clipped at t = {self.run.sim.time:.4g} s: "
            f"with fluid.tau_max = {rh.tau_max:g} an unyielded region is a fluid only {ratio:.3g} times more viscous "
            f"than the flowing one, so plugs creep (a channel three quarters plug: 63% off at tau_max = 5); "
            f"raise fluid.tau_max (e.g. {100 * (rh.tau0 - 0.5) + 0.5:.3g}) and lower time.dt if check asks")
        if self.run.sim.progress:
            print(f"warning: {self.clipping_warning}", file=sys.stderr, flush=True)
        return frac

    def obstacle_forces(self):
        """The momentum exchange of this step and of the last one, averaged: near tau = 1/2
        the post-collision populations carry a non-equilibrium part that changes sign every
        step ((1 - 1/tau) per step), so one step's force alternates (the main job's barrier,
        tau 0.51: 11.9 N on even steps, 7.3 N on odd ones, at dx = 6.25 mm; a series row every
        70 steps would read the high one). The other population copy still holds the last
        step's post-collision populations and their slots. At step 0 only this step's."""
        fl, comm = self.fluid, self.run.comm
        forces = fl.obstacle_forces_global(comm)
        if self.run.sim.step > 0:
            last = fl.links.obstacle_forces_global(comm, fl.F, (1 - fl.parity) * 19 * fl.GS, fl.GS, fl.flag)
            forces = 0.5 * (forces + last)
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
            st["fluid/boundary_inflow"] = ("particles", int_entry(run.comm.Get_rank(), f.boundary_inflow, "inflow"))
        return st

    def load_state(self, state):
        f = self.fluid
        if "fluid/f" in state:  # a z re-split moves the populations in place (Run.resplit)
            f.copy(f.parity)[:, 1:-1, 1:-1, 1:-1] = state["fluid/f"][1]
        if "fluid/boundary_inflow" in state:  # the total goes to rank 0
            rec = state["fluid/boundary_inflow"][1]
            total = int_total(rec, "inflow")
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
        """`fill`: the scene's initial liquid fraction of the ghosted block; None: no initial
        state (load_state puts one in: a re-split)."""
        from parlbm.freesurface import FreeSurface

        self.fs = fs = FreeSurface(fluid_phase.fluid)
        fluid_phase.surface = self
        if fill is None:
            return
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
                "surface": [Piece(conv, fs.mark, (fs.h_flag,)),
                            Piece(conv, fs.close_after_filling, (fs.h_flag,)),
                            Piece(conv, fs.close_after_emptying, (fs.h_flag,) + ((fs.x_mom,) if fs.x_mom.active else ())),
                            Piece(conv, fs.excess_shares, (fs.h_share,)),
                            Piece(conv, fs.gather_shares),
                            Piece("free surface: flag, mass, fill halo exchange", None,
                                  (fs.h_flag, fs.x_fill))],
                # after the population halo, which starts with the flags' (one wait, not two):
                # the lists read the flags only; the wall links' fill reads the wetted cells
                "lists": [Piece("free surface: runs and interface lists", fs.rebuild)]}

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

    substeps = 1  # DEM steps per run step (the coupling sets it: Granular.substeps)

    def pieces(self):
        # DEM books its own timers (neighbour, forces, integration, communication)
        return {"particles": [Piece(None, self._steps)]}

    def _steps(self):
        for _ in range(self.substeps):
            self.granular.step()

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


class CouplingPhase(Phase):
    """Fluid-particle coupling (parlbm.coupling.Coupling): the particles are moving solids of
    the lattice (moving bounce-back, momentum exchange, covered and uncovered cells), and
    each run step of the fluid's dt is one lattice-Boltzmann step followed by `substeps` DEM
    steps (Granular.substeps) with a hydrodynamic force and torque held over them: HYDRO =
    "averaged" (default), the mean of the momentum exchange of this step and the last one, or
    "held", this step's. Measured on the settling sphere (jobs/scenes/settling_sphere.toml,
    tau 0.74, 3000 steps): the same settling speed (7.6219 and 7.6218 mm/s) and fluctuation
    (4.39%, from the cells the sphere crosses). At low viscosity the step's force alone is
    unstable: a sphere of twice the liquid's density started at 0.015 (lattice) in a liquid
    at rest with tau 0.515 gets forces alternating in sign and growing each step (blown up
    after 50 steps; the non-equilibrium populations alternate when tau is near 1/2); with the
    average it slows down smoothly, also at tau 0.503. Buoyancy comes from the fluid's
    pressure on the links: the fluid carries gravity, the DEM the grains' full weight.

    Pieces: "map" (ghost copies of the particles near the block faces, the map, the fluid
    runs), "boundaries" (after the fluid's halo exchange and wall links: the moving links'
    slots and their momentum exchange in one pass), "forces" (the per-particle sums, exact
    fixed point over the links and cells of every rank (Coupling.forces_fixed,
    Migrator.return_sums), plus the normal lubrication corrections with the other grains and
    the walls, into Granular.hydro_force / hydro_torque)."""

    name = "coupling"
    columns = ("hydro_force_x", "hydro_force_y", "hydro_force_z", "coupling_mass_in")
    HYDRO = "averaged"  # or "held"
    LUBRICATION = True
    REFILL = "equilibrium"  # of the uncovered cells (parlbm.coupling.Coupling; "neq" measured, see the class doc)
    IMPULSE = True  # the covered and uncovered cells' momentum goes to the particle
    CHECKPOINT_COVERAGE = {
        "mapped": "state coupling/mapped (the particles as the last map put them on the lattice); "
                  "flags, cells and links are re-derived from it",
        "ghost_ids": "scratch of one step (map -> forces)",
        "rows": "scratch of one step (map -> forces)",
        "prev_ids": "state coupling/last_force (the ids of prev)",
        "prev": "state coupling/last_force (the last step's momentum exchange of each particle, lattice)",
    }
    LAST = np.dtype([("id", np.int64), ("x", np.float64, 3), ("f", np.float64, 6)])
    GHOST = np.dtype([("id", np.int64), ("x", np.float64, 3), ("x0", np.float64, 3), ("v", np.float64, 3),
                      ("w", np.float64, 3), ("q", np.float64, 4), ("radius", np.float64), ("shape", np.int64),
                      ("m", np.float64)])

    def __init__(self, run, fluid_phase, granular_phase, initial=True):
        """`initial`: map the particles of the initial state onto the lattice (False: a
        re-split, whose load_state maps the particles of the state it loads)."""
        from parlbm.coupling import Coupling

        self.run = run
        self.fluid = fluid_phase.fluid
        self.surface = fluid_phase.surface.fs if fluid_phase.surface is not None else None
        self.granular_phase = granular_phase
        g = self.granular = granular_phase.granular
        p = run.units
        self.dx, self.dt = p.dx, p.dt
        self.cp = Coupling(self.fluid, g.shapes, refill=self.REFILL, impulse=self.IMPULSE)
        if self.surface is not None:
            from parlbm.freesurface import RHO_GAS

            fs = self.surface
            self.cp.attach_free_surface(fs.flat["mass"], fs.flat["phi"], RHO_GAS)
            fs.skip_dry = False  # a particle's cells turn liquid where it leaves them, in any plane
        granular_phase.substeps = g.substeps(p.dt)
        s = g.store
        sh = g.shapes
        rmax = float(np.max(s.radius[:s.n] * sh.bound[s.shape[:s.n]])) if s.n else 0.0
        rmax = run.comm.allreduce(rmax, op=_max())
        # particles whose bounding sphere can reach a block's ghost layer, and their
        # lubrication partners (gaps below LUB_H_C), are on that block
        self.width = 2.0 * rmax + 2.0 * self.dx
        split = np.asarray(run.grid.dims) > 1
        if split.any() and self.width > float(np.min(g.mig.min_block[split])) * (1 + 1e-9):
            from parlbm.errors import UserError

            cells = int(math.ceil(self.width / self.dx - 1e-9))
            raise UserError(f"the coupling needs blocks at least {cells} cells wide (two bounding diameters of the "
                            f"largest particle and two cells), the process grid {list(run.grid.dims)} gives "
                            f"{int(round(float(np.min(g.mig.min_block[split])) / self.dx))}: use fewer ranks or "
                            "another parallel.grid")
        self.mu = (self.fluid.tau - 0.5) / 3.0  # lattice dynamic viscosity (rho = 1)
        wp, wn, _ = g.walls
        self.walls = (np.ascontiguousarray(wn, dtype=np.float64),
                      np.einsum("ka,ka->k", wn, wp / self.dx)) if len(wn) else None
        self.mapped = None
        self.ghost_ids = np.zeros(0, np.int64)
        self.rows = None
        self.prev_ids, self.prev = None, None  # the last step's force of the particles on or near this block
        self.substeps = granular_phase.substeps
        if initial:  # the particles of the initial state on the lattice
            self._map()
            self._surface_after_map()
            self.fluid.prepare()
            self.cp.fill()

    # -- time step -----------------------------------------------------------------------
    def pieces(self):
        cp = self.cp
        # with a free surface the ghosts' flags, mass and fill of the cells the map changed
        # are the owners' before the conversions read them (the runs and interface lists are
        # rebuilt by the free surface's last piece)
        fs = self.surface
        after = (fs.h_flag, fs.h_mass, fs.h_phi) if fs is not None else ()
        return {"map": [Piece("coupling: map", self._map, after)],
                "boundaries": [Piece("coupling: moving links", cp.fill)],
                "forces": [Piece("coupling: force sums, lubrication", self._forces)]}

    def _gather(self):
        """The rows to map: the owned particles and the ghost copies of the particles of the
        neighbouring blocks that can reach this block, once each, in id order, in lattice
        units. Positions are the owner's (unshifted: the map makes the periodic images), so a
        particle has the same bits on every rank. Collective."""
        g = self.granular
        s, n = g.store, g.store.n
        rec = np.empty(n, self.GHOST)
        rec["id"], rec["x"], rec["x0"] = s.id[:n], s.x[:n], s.x[:n]
        rec["v"], rec["w"], rec["q"] = s.v[:n], s.w[:n], s.q[:n]
        rec["radius"], rec["shape"], rec["m"] = s.radius[:n], s.shape[:n], s.m[:n]
        # without other ranks the ghosts are periodic copies of the owned particles (the map
        # makes the images itself)
        ghosts = g.mig.ghosts(s.x[:n], self.width, lambda rows: rec[rows]) if g.mig.peers else rec[:0]
        self.ghost_ids = np.ascontiguousarray(ghosts["id"])
        both = np.concatenate([rec, ghosts]) if len(ghosts) else rec
        ids = both["id"]
        order = np.argsort(ids, kind="stable")  # owned rows first among copies of one id
        first = np.ones(len(order), bool)
        first[1:] = ids[order][1:] != ids[order][:-1]
        take = order[first]
        self.rows = take  # < n: owned row; else ghost row take - n
        sel = both[take]
        d = self.dx
        # "xl", not "x": the checkpoint entry of these rows is a book every rank reads whole
        # (decomposition.redistribute routes rows with an "x" column to their owners)
        return {"id": sel["id"], "xl": sel["x0"] / d, "q": sel["q"], "v": sel["v"] * (self.dt / d),
                "w": sel["w"] * self.dt, "shape": sel["shape"], "radius": sel["radius"] / d,
                "m": self.run.units.mass_lattice(sel["m"])}

    def _map(self, rows=None):
        m = self._gather() if rows is None else rows
        changed = self.cp.map(m["xl"], m["q"], m["v"], m["w"], m["shape"], m["radius"], m["id"])
        self.mapped = m
        if (changed or rows is not None) and self.surface is None:
            self.fluid.rebuild_runs()

    def _surface_after_map(self):
        """Outside the time step (set-up, restart): the ghosts of what the map changed, and
        the free surface's runs and lists. Collective."""
        fs = self.surface
        if fs is not None:
            for h in (fs.h_flag, fs.h_mass, fs.h_phi):
                h.exchange()
            fs.rebuild()

    def _forces(self):
        """Hydrodynamic force and torque on the owned particles (SI) into the DEM. Collective."""
        g, cp, p = self.granular, self.cp, self.run.units
        n = g.store.n
        terms = cp.forces_fixed().astype(np.float64)  # integer valued: exact in return_sums below 2^52
        if len(terms) and np.abs(terms).max() >= 2.0 ** 52:
            raise FloatingPointError("coupling: a particle's hydrodynamic force sum is out of the fixed-point range")
        own = self.rows < n
        tot = g.mig.return_sums(g.store.id[:n], self.rows[own], terms[own], self.ghost_ids, self.rows[~own] - n,
                                terms[~own]) if g.mig.peers else self._own_sums(terms, self.rows, n)
        force, torque = cp.corrected(cp.fixed_value(tot), cp.rho_ref)
        if self.HYDRO == "averaged":
            raw = np.hstack([force, torque])
            used = self._average(g.store.id[:n], raw)
            self._share(raw)
            force, torque = used[:, :3], used[:, 3:]
        if self.LUBRICATION:
            lf, lt = cp.lubrication(self.mu, self.walls, mass=self.mapped["m"])
            at = np.empty(n, np.int64)
            at[self.rows[own]] = np.flatnonzero(own)
            force = force + lf[at]
            torque = torque + lt[at]
        force, torque = p.force_si(force), p.torque_si(torque)
        g.hydro_force[:] = force
        g.hydro_torque[:] = torque

    def _average(self, ids, raw):
        """(raw + the last step's raw) / 2 of each owned particle, by id; raw itself at the
        first step of a run. Local."""
        if self.prev_ids is None:
            return raw
        at = np.minimum(np.searchsorted(self.prev_ids, ids), max(len(self.prev_ids) - 1, 0))
        if len(ids) and (not len(self.prev_ids) or np.any(self.prev_ids[at] != ids)):
            raise RuntimeError("coupling: a particle's force of the last step is missing on its new owner")
        return 0.5 * (raw + self.prev[at]) if len(ids) else raw

    def _share(self, raw):
        """Keep this step's raw force of the owned particles and, by a ghost exchange, of the
        neighbours' particles near this block: a particle that moves to this block during the
        DEM steps finds its last force here. Collective."""
        g = self.granular
        s, n = g.store, g.store.n
        rec = np.empty(n, self.LAST)
        rec["id"], rec["x"], rec["f"] = s.id[:n], s.x[:n], raw
        ghosts = g.mig.ghosts(s.x[:n], self.width, lambda rows: rec[rows]) if g.mig.peers else rec[:0]
        both = np.concatenate([rec, ghosts]) if len(ghosts) else rec
        ids, first = np.unique(both["id"], return_index=True)  # copies of one id hold the same bits
        self.prev_ids, self.prev = ids, both["f"][first]

    @staticmethod
    def _own_sums(terms, rows, n):
        """Without other ranks every row is owned, once."""
        out = np.zeros((n, terms.shape[1]))
        out[rows] = terms
        return out

    # -- registry ------------------------------------------------------------------------------
    def series(self, interval):
        from parlbm.diagnostics import exact_sum

        hf = self.granular.hydro_force
        out = {f"hydro_force_{a}": exact_sum(self.run.comm, hf[:, k]) for k, a in enumerate("xyz")}
        p = self.run.units
        out["coupling_mass_in"] = self.mass_in() * p.density * p.dx**3
        return out

    def mass_in(self):
        """The fluid mass (lattice) the coupling added since the start of the run: cells
        uncovered minus cells covered (the particles of the set-up included) plus what the
        moving links brought in (into fluid cells: what they streamed; the last fill's links
        arrive at the next stream-collide); exact fixed-point sums, the same on any decomposition.
        fluid_mass - this is constant to round-off. Collective."""
        from parlbm.kernels.coupling import MASS_EXP

        cp = self.cp
        total = sum(self.run.comm.allgather(cp.book_cells_fixed + cp.book_links_fixed - cp.pending_fixed))
        return math.ldexp(float(total), -MASS_EXP)

    def state(self):
        """The particles as the last map took them (owned rows; lattice units): the flags,
        cells and links of the step are re-derived from them on restart (the DEM has moved the
        particles on since)."""
        m, s = self.mapped, self.granular.store
        own = self.rows < s.n
        st = {"coupling/mapped": ("particles", {k: np.ascontiguousarray(v[own]) for k, v in m.items()})}
        # the mass book (mass_in), one row per rank as two int64 words
        book = self.cp.book_cells_fixed + self.cp.book_links_fixed
        st["coupling/mass_book"] = ("particles", int_entry(self.run.comm.Get_rank(), book, "book"))
        if self.HYDRO == "averaged":  # the owned particles' (a book: every rank reads them all)
            ids = s.id[:s.n]
            if self.prev_ids is None:
                last = np.zeros((0, 6))
                ids = ids[:0]
            else:
                at = np.minimum(np.searchsorted(self.prev_ids, ids), max(len(self.prev_ids) - 1, 0))
                keep = self.prev_ids[at] == ids if len(self.prev_ids) else np.zeros(len(ids), bool)
                ids, last = ids[keep], self.prev[at[keep]]
            st["coupling/last_force"] = ("particles", {"id": np.ascontiguousarray(ids),
                                                       "force": np.ascontiguousarray(last[:, :3]),
                                                       "torque": np.ascontiguousarray(last[:, 3:])})
        return st

    def load_state(self, state):
        """Clear the particle cells, then map the particles of the checkpoint (every rank reads
        them all) onto the loaded populations: the flags, cells, links and runs of the step the
        checkpoint was written at. Collective."""
        fl, cp, fs = self.fluid, self.cp, self.surface
        # with a free surface the checkpoint's flags, mass and fill are already the map's
        saved = (fl.flag.copy(), fs.mass.copy(), fs.phi.copy()) if fs is not None else None
        fl.flag[fl.flag == boundaries.PARTICLE] = boundaries.FLUID
        cp.pid[:] = -1
        cp.n_cells = 0
        cols = state["coupling/mapped"][1]
        order = np.argsort(cols["id"], kind="stable")
        rows = {k: np.ascontiguousarray(np.asarray(v)[order]) for k, v in cols.items()}
        self._map(rows)
        if saved is not None:
            fl.flag[...], fs.mass[...], fs.phi[...] = saved
            fs.rebuild()
        cp.book_cells_fixed, cp.book_links_fixed = 0, 0
        if "coupling/mass_book" in state:  # the total goes to rank 0
            rec = state["coupling/mass_book"][1]
            total = int_total(rec, "book")
            cp.book_cells_fixed = total if self.run.comm.Get_rank() == 0 else 0
        s = self.granular.store
        ids = s.id[:s.n]
        at = np.searchsorted(ids[np.argsort(ids)], rows["id"]) if s.n else np.zeros(len(rows["id"]), np.int64)
        own = (at < s.n) & (ids[np.argsort(ids)][np.minimum(at, max(s.n - 1, 0))] == rows["id"]) if s.n else at < 0
        self.rows = np.where(own, np.argsort(ids)[np.minimum(at, max(s.n - 1, 0))] if s.n else 0,
                             s.n + np.arange(len(own)))
        if self.HYDRO == "averaged":
            last = state["coupling/last_force"][1]
            ids = np.asarray(last["id"], np.int64)
            order = np.argsort(ids, kind="stable")
            f = np.hstack([np.asarray(last["force"]).reshape(-1, 3), np.asarray(last["torque"]).reshape(-1, 3)])
            # none: checkpointed before the first step (or no particles)
            self.prev_ids, self.prev = (ids[order], f[order]) if len(ids) else (None, None)

    def restored(self):
        """After the fluid's halo exchange and wall links: the moving links. Collective."""
        book = (self.cp.book_links, self.cp.book_links_fixed)
        # the checkpoint's interface masses already hold what the links bring (fill adds it)
        mass = self.surface.mass.copy() if self.surface is not None else None
        self.cp.fill()
        self.cp.book_links, self.cp.book_links_fixed = book
        if mass is not None:
            self.surface.mass[...] = mass

    def kernels(self):
        from parlbm.kernels import coupling as kc

        return [], [kc.component_images, kc.map_cells, kc.touch_cells, kc.add_links, kc.merge_links,
                    kc.fill_and_force, kc.missing_faces, kc.covered_transfer, kc.neighbour_density, kc.refill,
                    kc.lubrication_pairs, kc.lubrication_walls]\
            + ([kc.classify_uncovered] if self.surface is not None else [])

    def info(self):
        return {"dem_substeps": self.substeps}

    def roots(self):
        return (self.cp,)


NOTHING_TO_SIMULATE = "the scene has neither [fluid] nor [particles]: nothing to simulate"


def unsupported(scene):
    """Why this build cannot run `scene` (a UserError), or None: the combinations of phases
    that do not exist yet. Not collective."""
    from parlbm.errors import UserError

    if scene.fluid is None and not scene.has_particles:
        return UserError(NOTHING_TO_SIMULATE)
    return None


def build(run, restoring=None, buffer=None, links=None):
    """The phases of `run.scene`, in time-step order. `restoring`: None for a new run (the
    initial state from the scene), else the phase names of the run whose state load_state
    will put in next (a re-split): the same phases, without the initial state (the fill, the
    equilibrium populations: the state's interior and the halo exchanges after it set every
    cell that is not solid; the ghost cells of walls and open faces are solid, from the
    scene's flags). `buffer`, `links`: the last block's populations and wall links
    (parlbm.fluid.Fluid). Collective."""
    scene = run.scene
    phases = []
    if scene.fluid is not None:
        fluid = FluidPhase(run, buffer, links)
        phases.append(fluid)
        if fluid.fluid.rheology is not None:
            phases.append(RheologyPhase(fluid))
        if restoring is None:
            fill = boundaries.fill_fraction(scene, run.units, run.sub)
            surface = _has_gas(run, fluid.fluid, fill)  # a fully filled scene pays nothing for a free surface
        else:
            surface, fill = FreeSurfacePhase.name in restoring, None
        if surface:
            phases.append(FreeSurfacePhase(fluid, run, fill))
        else:
            # between stream-collide and halo exchange only the kernels and the coupling's
            # refill write populations: the kernels write the periodic images within the
            # block too, the refill those of its cells (kernels.coupling.wrap_images)
            fluid.fluid.kernel_wrap()
        if restoring is None:
            fluid.start()
    if scene.has_particles:
        granular = GranularPhase(run)
        phases.append(granular)
        if scene.fluid is not None:
            # after the fluid's phases: its pieces in the slots "map", "boundaries" (after the
            # fluid's halo exchange and wall links) and "forces"
            phases.append(CouplingPhase(run, fluid, granular, initial=restoring is None))
    return phases


def _has_gas(run, fluid, fill):
    from mpi4py import MPI

    inner = (fluid.flag != boundaries.SOLID)[1:-1, 1:-1, 1:-1]
    return bool(run.comm.allreduce(bool((fill[1:-1, 1:-1, 1:-1][inner] < 1.0).any()), op=MPI.LOR))


def _max():
    from mpi4py import MPI

    return MPI.MAX
