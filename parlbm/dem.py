"""The granular (DEM) phase: particles from the scene, contacts, integration, ranks.

`Granular(scene, comm, grid, dt=None, integrator="gear")`; every method that communicates says
so. One step (`step()`, collective):
  1. predict (Gear) or first half-kick and drift (velocity Verlet) of the owned particles;
  2. periodic wrap, migration of particles whose centre of mass left the block (full state:
     Gear derivatives and contact history travel with them);
  3. ghost copies of the particles within the interaction range 2 * (largest bounding radius)
     of a face, edge or corner go to the neighbours;
  4. component positions, linked cells (rebuilt every step), contact forces on owned
     particles from all partners, summed in the canonical contact-key order;
  5. correct (Gear) or second half-kick (Verlet) with contact + hydro forces + gravity.
Owner computes: the results are the same on any number of ranks (to round-off: identical
arithmetic, so in practice bit for bit).

Time step (automatic when dt is None): DT_FRACTION = 1/30 of the smallest Hertz contact time
over particle-particle (smallest particle of each shape/material, m* = m/2, R* = R/2) and
particle-wall pairs at the largest expected impact speed
v = max(time.characteristic_velocity, sqrt(2 |g| H), largest initial speed) (H: extent of
the domain along gravity). With the Gear scheme, 1/30 gives the elastic peak force and contact
time to 5e-4 and 1e-4, the restitution to 1% (e = 0.3) and 0.2% (e = 0.8) at impact speeds
from 0.1 to 1 of the design speed, and the stick-slip tangential response to a few percent
(tests/test_dem.py measure these): the damping term (~delta^(1/4)) and the tangential
oscillation (1.7x faster than the normal one) are the limiting parts. `substeps(dt_lbm)` gives the whole
number of DEM steps per fluid step and sets dt = dt_lbm / n.
"""
from __future__ import annotations

import math
import time as _time

import numba
import numpy as np

from decomposition.cartesian import ProcessGrid
from decomposition.migration import Migrator
from parlbm import contacts as C
from parlbm.kernels import dem as K
from parlbm.particles import ParticleStore, ShapeTable, generate, quat_matrix, quat_mul

DT_FRACTION = 1.0 / 30.0
SERIAL_BELOW = 4000  # particles (owned + ghosts) below which the kernels run on one thread
INTEGRATORS = ("gear", "verlet")


def _sum(comm, v):
    return comm.allreduce(v) if comm is not None else v


class _Serial:
    """Stands in for a communicator of one rank (diagnostics.exact_sum without MPI)."""

    @staticmethod
    def allreduce(v, op=None):
        return v


# The checkpoint coverage (tests/test_checkpoint.py): every field of the particle store is a
# column of the state entry dem/particles (Granular.state: the owned records); ghost rows are
# re-derived by the next step's distribution. Declared here, where the store's state is kept.
ParticleStore.CHECKPOINT_COVERAGE = {k: "the owned rows are state dem/particles; ghost rows and the spare contact "
                                        "history buffers are re-derived by the next step"
                                     for k in ("id", "x", "v", "q", "w", "m", "inertia", "radius", "mat", "shape",
                                               "gx", "gw", "gq", "f", "t", "hf", "ht", "hn", "hkey", "hxi",
                                               "hn2", "hkey2", "hxi2", "n", "ng")}


class Granular:
    """DEM phase of a scene on the ranks of ``grid`` (a ProcessGrid over ``comm``; None: made
    from the scene with its domain.dx cells and parallel.grid). Collective construction.

    Public: ``dt``, ``step_count``, ``time``, ``store`` (ParticleStore: owned rows 0..n-1),
    ``shapes``, ``materials``; ``hydro_force`` / ``hydro_torque`` (views of the owned rows,
    N and N m, added to the contact forces; they travel with the particles).
    Options: ``integrator`` "gear" | "verlet"; ``max_contacts`` per particle (contact table
    size); ``rolling_friction`` mu_r (0: off); ``gravity`` (default: the scene's domain gravity);
    ``fixed_material``: name of a material whose particles are held in place (a rough bed of
    glued grains: they take part in contacts but never move).
    """

    CHECKPOINT_COVERAGE = {
        "step_count": "state dem/clock", "time": "state dem/clock", "dt": "state dem/clock",
        "_primed": "state dem/clock",
        "_cx": "scratch of a step (component positions)", "_cr": "scratch of a step (component radii)",
        "_cpar": "scratch of a step", "_cloc": "scratch of a step", "_cfirst": "scratch of a step",
        "_ckey": "scratch of a step", "_cf": "scratch of a step (contact forces, obstacle_forces)",
        "_ck": "scratch of a step", "_ncont": "scratch of a step (contact counts)",
        "_comp_cap": "scratch capacity", "_forces_valid": "derived: the contacts of the last step",
        "timers": "timing only",
    }

    def __init__(self, scene, comm, grid=None, dt=None, integrator="gear", max_contacts=24,
                 rolling_friction=0.0, gravity=None, fixed_material=None):
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
        self.scene, self.comm, self.integrator = scene, comm, integrator
        dom = scene.domain
        shape = tuple(int(round(s / dom.dx)) for s in dom.size)
        self.grid = grid if grid is not None else ProcessGrid(comm, shape, dom.periodic, scene.parallel.grid)
        self.mig = Migrator(self.grid, dom.dx)
        self.length = self.mig.length
        self.gravity = np.array(dom.gravity if gravity is None else gravity, float)
        self.rolling = float(rolling_friction)
        P = scene.particles
        self.materials = C.MaterialTable(P.materials, scene.wall_material)
        self.walls = C.walls(scene, self.length)
        self.open_faces = C.open_faces(scene)
        self.obstacles = C.obstacles(scene)
        self.shapes = ShapeTable()
        allp = generate(scene, self.shapes)
        self.n_global = len(allp["id"])
        self._fixed = None
        if fixed_material is not None:
            names = [m.name for m in P.materials]
            sel = allp["mat"] == names.index(fixed_material)
            self._fixed = (names.index(fixed_material), allp["id"][sel], allp["x"][sel].copy(), allp["q"][sel].copy())
        self.store = s = ParticleStore(max_contacts, max(64, self.n_global // self.grid.size + 64))
        mine = self.mig.owners(allp["x"]) == self.grid.rank
        rec = np.zeros(int(mine.sum()), s.record_dtype)
        for k in ("id", "x", "v", "w", "q", "radius", "mat", "shape"):
            rec[k] = allp[k][mine]
        self._mass_props(rec)
        s.set_owned(rec)
        sh = self.shapes
        rmax = float(np.max(allp["radius"] * sh.bound[allp["shape"]])) if self.n_global else 0.0
        cmax = float(np.max(allp["radius"] * sh.max_component[allp["shape"]])) if self.n_global else 0.0
        self.width = 2.0 * rmax * 1.0001     # ghost range: two bounding radii
        self.cell = 2.0 * cmax * 1.0001      # cell size: largest component interaction diameter
        self.cells = C.CellGrid()
        self._comp_cap = 0
        self.step_count, self.time = 0, 0.0
        self.timers = {"neighbour": 0.0, "forces": 0.0, "integration": 0.0, "communication": 0.0}
        self.dt = float(dt) if dt is not None else self.auto_dt(allp)
        self.dt_max = self.dt  # substeps() never exceeds it
        self._primed = False
        self._forces_valid = False  # the contact table of the owned rows is the last step's

    # -- set-up ----------------------------------------------------------------------------
    def _mass_props(self, rec):
        sh, rho = self.shapes, self.materials.density[rec["mat"]]
        st, R = rec["shape"], rec["radius"]
        rec["m"] = rho * sh.volume[st] * R ** 3
        rec["inertia"] = (rho * R ** 5)[:, None] * sh.inertia[st]

    def impact_speed(self, allp=None):
        """Largest expected impact speed (m/s): characteristic velocity, sqrt(2 g H), initial speeds."""
        sc = self.scene
        g = np.linalg.norm(self.gravity)
        H = float(abs(np.dot(self.length, self.gravity)) / g) if g > 0 else 0.0
        v = max(sc.time.characteristic_velocity or 0.0, math.sqrt(2 * g * H))
        if allp is not None and len(allp["v"]):
            v = max(v, float(np.linalg.norm(allp["v"], axis=1).max()))
        return v if v > 0 else 1.0

    def auto_dt(self, allp):
        """DT_FRACTION of the smallest Hertz contact time at the largest impact speed (s)."""
        if self.n_global == 0:
            return 1e-4
        v = self.impact_speed(allp)
        mt, sh = self.materials, self.shapes
        tc = math.inf
        for st in np.unique(allp["shape"]):
            for ma in np.unique(allp["mat"]):
                sel = (allp["shape"] == st) & (allp["mat"] == ma)
                if not sel.any():
                    continue
                R = float(allp["radius"][sel].min())
                m = mt.density[ma] * sh.volume[st] * R ** 3
                rc = R * float(sh.rad[sh.first[st]:sh.first[st] + sh.count[st]].min())
                tc = min(tc, C.hertz_time(m / 2, rc / 2, mt.estar[ma, ma], v),
                         C.hertz_time(m, rc, mt.estar[ma, mt.wall], v))
        return DT_FRACTION * tc

    def substeps(self, dt_lbm):
        """Whole number of DEM steps per fluid step dt_lbm; sets dt = dt_lbm / n (no larger than
        the automatic step). Rescales the Gear derivatives. Local."""
        n = max(1, math.ceil(dt_lbm / self.dt_max * (1 - 1e-12)))
        self.set_dt(dt_lbm / n)
        return n

    def set_dt(self, dt):
        """Change the DEM step (the scaled Gear derivatives are rescaled). Local."""
        dt = float(dt)
        if self.integrator == "gear" and self._primed and dt != self.dt:
            s, n, r = self.store, self.store.n, dt / self.dt
            for k in range(4):
                s.gx[:n, k] *= r ** (k + 2)
            for k in range(5):
                s.gw[:n, k] *= r ** (k + 1)
                s.gq[:n, k] *= r ** (k + 1)
        self.dt = dt

    # -- hooks -----------------------------------------------------------------------------
    @property
    def hydro_force(self):
        return self.store.hf[:self.store.n]

    @property
    def hydro_torque(self):
        return self.store.ht[:self.store.n]

    # -- one step ----------------------------------------------------------------------------
    def _distribute(self):
        """Wrap, migrate, ghosts. Collective."""
        t0 = _time.perf_counter()
        s = self.store
        self.mig.wrap(s.x[:s.n])
        self._remove_outside()
        owners = self.mig.owners(s.x[:s.n])
        leaving = owners != self.grid.rank
        if self.mig.peers:
            rec = s.records(np.flatnonzero(leaving))
            _, arrivals = self.mig.migrate(rec, owners[leaving])
            s.keep_owned(~leaving, arrivals)
        elif leaving.any():
            raise RuntimeError("a particle's owner is another rank but this rank has no neighbours")
        s.ng = 0
        if self.mig.peers:
            g = self.mig.ghosts(s.x[:s.n], self.width, lambda rows: s.records(rows, s.ghost_dtype))
            s.set_ghosts(g)
        elif self.mig.links:  # periodic images on this rank alone: the same rows, no records
            s.copy_ghosts(*self.mig.self_ghosts(s.x[:s.n], self.width))
        self.timers["communication"] += _time.perf_counter() - t0

    def _remove_outside(self):
        """Drop the owned particles whose centre of mass crossed an open (pressure or outflow)
        face. Local."""
        s = self.store
        if not len(self.open_faces) or s.n == 0:
            return
        x = s.x[:s.n]
        out = np.zeros(s.n, bool)
        for a, hi in self.open_faces:
            out |= x[:, a] >= self.length[a] if hi else x[:, a] < 0.0
        if out.any():
            s.keep_owned(~out, s.records(np.zeros(0, np.int64)))

    def _forces(self, dt):
        """Contact forces and torques of the owned particles (current positions); springs advance
        by the tangential velocity times dt. Local."""
        t0 = _time.perf_counter()
        s, sh = self.store, self.shapes
        nt = s.n + s.ng
        ncomp = int(sh.count[s.shape[:nt]].sum()) if nt else 0
        if ncomp > self._comp_cap or not hasattr(self, "_cpar"):  # also a rank that starts empty
            cap = max(ncomp, 2 * self._comp_cap, 64)
            self._cfirst = np.zeros(max(cap, s.capacity) + 1, np.int64)
            self._cpar, self._cloc = np.zeros(cap, np.int64), np.zeros(cap, np.int64)
            self._cx, self._cr = np.zeros((cap, 3)), np.zeros(cap)
            self._comp_cap = cap
        if len(self._cfirst) < s.capacity + 1:
            self._cfirst = np.zeros(s.capacity + 1, np.int64)
        if not hasattr(self, "_ckey") or len(self._ckey) < s.capacity:
            self._ckey = np.zeros((s.capacity, s.max_contacts), np.int64)
            self._cf = np.zeros((s.capacity, s.max_contacts, 3))
            self._ck = np.zeros((s.capacity, s.max_contacts), np.int64)
            self._ncont = np.zeros((s.capacity, 2), np.int64)
        K.component_index(nt, s.shape, sh.first, sh.count, self._cfirst, self._cpar, self._cloc)
        K.component_positions(nt, s.x, s.q, s.radius, s.shape, sh.first, sh.off, sh.rad, self._cfirst,
                              self._cx, self._cr)
        cg = self.cells
        lo, h, dims = cg.setup(self._cx, ncomp, self.cell)
        K.build_cells(ncomp, self._cx, lo, h, dims, cg.cell_of, cg.cell_start, cg.items)
        t1 = _time.perf_counter()
        mt, (wp, wn, wv), (ot, op) = self.materials, self.walls, self.obstacles
        K.contact_forces(s.n, dt, s.id, s.x, s.v, s.w, s.m, s.mat, self._cfirst, self._cpar, self._cloc,
                         self._cx, self._cr, cg.cell_of, cg.cell_start, cg.items, dims, wp, wn, wv, ot, op, mt.wall,
                         mt.estar, mt.gstar, mt.mu, mt.alpha, self.rolling,
                         s.hn, s.hkey, s.hxi, s.hn2, s.hkey2, s.hxi2, self._ckey, self._ck, s.f, s.t, self._ncont,
                         self._cf)
        s.swap_history()
        self._forces_valid = True
        if s.n and self._ncont[:s.n, 0].min() < 0:
            raise RuntimeError(f"a particle has more than max_contacts = {s.max_contacts} contacts: "
                               "raise Granular(max_contacts=...)")
        t2 = _time.perf_counter()
        self.timers["neighbour"] += t1 - t0
        self.timers["forces"] += t2 - t1

    def _prime(self):
        """First force evaluation (springs unchanged) and initial accelerations. Collective."""
        self._distribute()
        self._forces(0.0)
        s, n = self.store, self.store.n
        K.verlet_second(n, 0.0, s.v, s.gx, s.w, s.gw, s.q, s.m, s.inertia, s.f, s.t, s.hf, s.ht, self.gravity)
        if self.integrator == "gear":  # unscaled accelerations -> scaled Nordsieck entries
            dt = self.dt
            s.gx[:n, 0] *= 0.5 * dt ** 2
            w0 = np.concatenate([np.zeros((n, 1)), s.w[:n]], axis=1)
            a0 = np.concatenate([np.zeros((n, 1)), s.gw[:n, 0]], axis=1)
            q1 = 0.5 * quat_mul(w0, s.q[:n])                       # dq/dt = 1/2 (0, w) q
            s.gq[:n, 0] = dt * q1
            s.gq[:n, 1] = 0.25 * dt ** 2 * (quat_mul(a0, s.q[:n]) + quat_mul(w0, q1))
            s.gw[:n, 0] *= dt
        self._primed = True
        self._hold_fixed()

    def step(self):
        """One DEM step. Collective."""
        threads = numba.get_num_threads()
        if self.store.n + self.store.ng < SERIAL_BELOW:  # thread start-up costs more than it saves
            numba.set_num_threads(1)
        try:
            self._step()
        finally:
            numba.set_num_threads(threads)

    def _step(self):
        if not self._primed:
            self._prime()
        s, dt = self.store, self.dt
        t0 = _time.perf_counter()
        if self.integrator == "gear":
            K.gear_predict(s.n, dt, s.x, s.v, s.gx, s.w, s.gw, s.q, s.gq)
        else:
            K.verlet_first(s.n, dt, s.x, s.v, s.gx, s.w, s.gw, s.q)
        self.timers["integration"] += _time.perf_counter() - t0
        self._distribute()
        self._forces(dt)
        t0 = _time.perf_counter()
        n = s.n
        if self.integrator == "gear":
            K.gear_correct(n, dt, s.x, s.v, s.gx, s.w, s.gw, s.q, s.gq, s.m, s.inertia, s.f, s.t, s.hf, s.ht,
                           self.gravity, K.GX, K.G1)
        else:
            K.verlet_second(n, dt, s.v, s.gx, s.w, s.gw, s.q, s.m, s.inertia, s.f, s.t, s.hf, s.ht, self.gravity)
        self._hold_fixed()
        self.timers["integration"] += _time.perf_counter() - t0
        self.step_count += 1
        self.time += dt

    def _hold_fixed(self):
        """Particles of the fixed material back to their initial place, at rest. Local."""
        if self._fixed is None:
            return
        mat, ids, x0, q0 = self._fixed
        s = self.store
        rows = np.flatnonzero(s.mat[:s.n] == mat)
        k = np.searchsorted(ids, s.id[rows])
        s.x[rows], s.q[rows] = x0[k], q0[k]
        for a in (s.v, s.w, s.gx, s.gw, s.gq):
            a[rows] = 0.0

    def run(self, n):
        """n DEM steps. Collective."""
        for _ in range(int(n)):
            self.step()
        return self

    # -- output ----------------------------------------------------------------------------
    def snapshot_particles(self):
        """Owned particles as DESIGN.md /particles arrays (SI). Local."""
        s, n = self.store, self.store.n
        return {"id": s.id[:n].copy(), "position": s.x[:n].copy(), "velocity": s.v[:n].copy(),
                "angular_velocity": s.w[:n].copy(), "orientation": s.q[:n].copy(),
                "radius": s.radius[:n].copy(), "mass": s.m[:n].copy(), "hydro_force": s.hf[:n].copy(),
                "hydro_torque": s.ht[:n].copy(), "contact_force": s.f[:n].copy()}

    def snapshot_components(self):
        """Components of the owned particles: position (k, 3), radius (k,), parent id (k,). Local."""
        s, sh, n = self.store, self.shapes, self.store.n
        cnt = sh.count[s.shape[:n]]
        par = np.repeat(np.arange(n), cnt)
        loc = np.arange(len(par)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        c = sh.first[s.shape[par]] + loc
        R = s.radius[par]
        off = np.einsum("kij,kj->ki", quat_matrix(s.q[par]), sh.off[c] * R[:, None])
        return {"position": s.x[par] + off, "radius": sh.rad[c] * R, "parent": s.id[par].copy()}

    def particle_kinetic_energies(self):
        """Translational + rotational kinetic energy of each owned particle (J). Local."""
        s, n = self.store, self.store.n
        wb = np.einsum("kji,kj->ki", quat_matrix(s.q[:n]), s.w[:n])
        return 0.5 * s.m[:n] * np.sum(s.v[:n] ** 2, axis=1) + 0.5 * np.sum(s.inertia[:n] * wb ** 2, axis=1)

    def kinetic_energy(self):
        """Kinetic energy of the owned particles (J). Local."""
        return float(np.sum(self.particle_kinetic_energies()))

    def diagnostics(self):
        """Global particle_count, particle_kinetic_energy (J), contact_count. Collective.
        The energy is an exact sum over the particles (diagnostics.exact_sum): the same bits
        on any rank count; the counts are integers."""
        from parlbm.diagnostics import exact_sum

        s, n = self.store, self.store.n
        nc = self._ncont[:n] if self._primed else np.zeros((0, 2), np.int64)
        pp, pw = int(nc[:, 0].sum()), int(nc[:, 1].sum())
        cnt, pp, pw = (int(v) for v in _sum(self.comm, np.array([n, pp, pw], np.int64)))
        ke = exact_sum(self.comm if self.comm is not None else _Serial(), self.particle_kinetic_energies())
        return {"particle_count": int(cnt), "particle_kinetic_energy": float(ke),
                "contact_count": int(round(pp / 2 + pw))}

    def particles_removed(self):
        """Particles that left the domain through open faces since the start (scene count
        minus particles present). Collective."""
        return self.n_global - int(_sum(self.comm, self.store.n))

    def obstacle_forces(self):
        """Force (N) that the particles exert on each scene obstacle in the last step: array
        (number of obstacles, 3), the same on every rank and on any number of ranks (exact
        fixed-point sums, see diagnostics.exact_sum). Collective."""
        from parlbm.diagnostics import exact_sum

        nobs = len(self.obstacles[0])
        out = np.zeros((nobs, 3))
        if nobs == 0:
            return out
        s, n = self.store, self.store.n
        per = [[] for _ in range(nobs)]
        if self._forces_valid and n:
            S = K.KEY_COMP * K.KEY_COMP
            nwall = len(self.walls[0])
            e = np.arange(s.max_contacts)[None, :] < s.hn[:n, None]
            ob = -1 - nwall - s.hkey[:n] // S       # obstacle index of each contact (partner key)
            sel = e & (ob >= 0) & (ob < nobs)
            f = self._cf[:n][sel]
            for o in range(nobs):
                per[o] = -f[ob[sel] == o]           # reaction: the force on the obstacle
        for o in range(nobs):
            v = np.asarray(per[o]).reshape(-1, 3)
            for a in range(3):
                out[o, a] = exact_sum(self.comm if self.comm is not None else _Serial, v[:, a])
        return out

    # -- restart ---------------------------------------------------------------------------
    def state(self):
        """Everything needed for an exact restart: {"particles": records of the owned particles
        (all fields incl. Gear derivatives and springs), "step", "time", "dt", "primed"}. Local."""
        return {"particles": self.store.records(), "step": self.step_count, "time": self.time,
                "dt": self.dt, "primed": self._primed}

    def load_state(self, state):
        """Restore from :meth:`state` (of this rank, or the concatenation over all ranks of any
        earlier run: the owned particles are picked by position). Local."""
        rec = np.asarray(state["particles"])
        mine = self.mig.owners(rec["x"]) == self.grid.rank
        self.store.set_owned(rec[mine])
        self._forces_valid = False
        self.step_count, self.time, self.dt = int(state["step"]), float(state["time"]), float(state["dt"])
        self.dt_max = max(self.dt_max, self.dt)
        self._primed = bool(state["primed"])
        if self._primed:
            self._ncont = np.zeros((self.store.capacity, 2), np.int64)
