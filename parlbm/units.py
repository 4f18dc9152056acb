"""SI scene -> lattice units (dx, dt, tau, gravity), conversions back to SI, stability limits.

Lattice units: dx = dt = 1 and the reference density is 1 (the fluid density in SI).
A lattice quantity q with SI dimension kg^a m^b s^c converts as q_si = q * rho^a dx^b dt^c,
with rho = fluid.density, so velocity u_si = u dx/dt, force F_si = F rho dx^4/dt^2 and
pressure p_si = (rho_lat - 1)/3 * rho dx^2/dt^2 (c_s^2 = 1/3).

Time step: `time.dt` if given; otherwise chosen so that the characteristic velocity U maps
to lattice velocity 0.1 (dt = 0.1 dx/U), with U = time.characteristic_velocity or
sqrt(2 |g| H), H the extent of the domain along gravity (the largest extent if g = 0).

Reference viscosity (for tau): newtonian `viscosity`; bingham `plastic_viscosity` (the
apparent viscosity at high shear, the lowest it gets); herschel_bulkley and power_law
`consistency * gamma_ref^(flow_index - 1)` at the reference shear rate gamma_ref = U/H
(yield stress not included). All divided by the density to give the kinematic viscosity.

Nothing here is collective.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from parlbm.errors import SceneError

# Target lattice velocity of the characteristic velocity when dt is chosen automatically:
# Mach 0.17, the usual compromise between compressibility error (~Ma^2) and time step.
TARGET_U_LATTICE = 0.1

# --- Stability limits (lattice units). Sources: Krueger et al., "The Lattice Boltzmann Method"
# (Springer 2017), chapters on stability, boundary conditions and TRT; Ginzburg et al. (2008)
# for TRT; REFERENCES.md for the method used here.
# BGK: tau -> 1/2 means viscosity -> 0; below tau = 0.5 + 1e-3 BGK goes unstable in practice
# for any flow with gradients (linear stability loses the margin as omega -> 2).
BGK_TAU_MARGIN = 1e-3
BGK_TAU_MIN = 0.5 + BGK_TAU_MARGIN
# Between 0.501 and 0.51 BGK runs but is noisy (checkerboard modes are barely damped).
BGK_TAU_WARN = 0.51
# TRT with Lambda = 3/16 keeps the odd (ghost) modes damped, stable much closer to 1/2.
TRT_TAU_MARGIN = 1e-5
TRT_TAU_MIN = 0.5 + TRT_TAU_MARGIN
TRT_TAU_WARN = 0.5 + 1e-3
# BGK with bounce-back: the effective wall position moves with tau (error ~ (tau - 1/2)^2);
# beyond tau = 2 it is off by a sizeable part of a cell (TRT with Lambda = 3/16 fixes it).
BGK_TAU_ACCURACY = 2.0
# Lattice Mach number u sqrt(3): the equilibrium is a low-Mach expansion, errors ~ Ma^2.
# Above Ma 0.35 (u ~ 0.2) runs typically blow up; above 0.2 the compressibility error is visible.
MACH_MAX = 0.35
MACH_WARN = 0.2
# Hydrostatic compressibility: with p = rho/3 the lattice density grows by 3 |g| H over a
# column of H cells; over 20% the weakly compressible model is no longer incompressible
# flow, over 5% it distorts the pressure and the free-surface mass noticeably.
HYDRO_MAX = 0.2
HYDRO_WARN = 0.05
# Cell Reynolds number u_lattice / nu_lattice (the characteristic velocity over the lattice
# viscosity): above it the grid does not resolve the viscous scale. Measured on a Taylor-Green
# vortex (32 x 32 cells, tests/test_stability_extremes.py): TRT (Lambda = 3/16) blew up at every
# Re_cell >= 100 tried with u >= 0.1 (and at >= 150 with u = 0.05), stayed stable at 30-75;
# BGK stayed stable up to Re_cell 510 with its decay rate off by 4% (Re_cell 100) to 24% (510).
CELL_RE_WARN = 90.0

ITEMSIZE = {"float64": 8, "float32": 4}
# Per cell: 19 populations x 2 copies (streaming source and destination) x itemsize,
# + 1 byte flag + 2 bytes boundary id. Free-surface and rheology fields not counted.
Q = 19


def _norm(v) -> float:
    return math.sqrt(sum(x * x for x in v))


def _e(x: float) -> str:
    """1e-3 style (not 0.001 or 1e-03)."""
    mant, exp = f"{x:.0e}".split("e")
    return f"{mant}e{int(exp)}"


@dataclass(frozen=True)
class LatticeParams:
    """Lattice parameters of a scene. Lattice quantities are None where there is no fluid.

    shape: cells per axis; dx (m), dt (s), steps to time.end; velocity_scale U (m/s) and
    length_scale H (m) as described in the module docstring; nu (SI, m^2/s) and nu_lattice,
    tau; gravity_lattice (3-vector); u_lattice = U dt/dx, mach = u_lattice sqrt(3);
    hydrostatic_cells: extent along gravity over the non-periodic axes, in cells;
    memory_bytes: estimate for the whole ghosted box on one rank.
    """

    shape: tuple[int, int, int]
    cells: int
    dx: float
    dt: float
    dt_source: str
    steps: int
    velocity_scale: float
    velocity_source: str
    length_scale: float
    density: float | None
    nu: float | None
    nu_lattice: float | None
    tau: float | None
    collision: str | None
    gravity_lattice: tuple[float, float, float]
    u_lattice: float
    mach: float
    hydrostatic_cells: float
    precision: str
    memory_bytes: int

    @classmethod
    def from_scene(cls, scene) -> "LatticeParams":
        """Lattice parameters of a validated Scene (SceneError where dt cannot be chosen)."""
        dom, time, fluid = scene.domain, scene.time, scene.fluid
        dx = dom.dx
        shape = tuple(int(round(s / dx)) for s in dom.size)
        g = _norm(dom.gravity)
        if g > 0:
            H = sum(s * abs(gi) for s, gi in zip(dom.size, dom.gravity)) / g
            hydro = sum(n * abs(gi) for n, gi, per in zip(shape, dom.gravity, dom.periodic) if not per) / g
        else:
            H, hydro = max(dom.size), 0.0
        if time.characteristic_velocity is not None:
            U, usrc = time.characteristic_velocity, "time.characteristic_velocity"
        else:
            U, usrc = math.sqrt(2.0 * g * H), "sqrt(2 g H)"
        if time.dt is not None:
            dt, dtsrc = time.dt, "time.dt"
        elif U > 0:
            dt, dtsrc = TARGET_U_LATTICE * dx / U, f"{TARGET_U_LATTICE:g} dx / U"
        else:
            raise SceneError("time.dt", None, "", raw=(
                "scene error: time.dt: required key is missing (gravity is zero and there is no "
                "time.characteristic_velocity to choose it from)"))
        steps = max(1, math.ceil(time.end / dt - 1e-9))
        nu = nu_lat = tau = collision = density = None
        if fluid is not None:
            density, collision = fluid.density, fluid.collision
            if fluid.rheology == "newtonian":
                mu = fluid.viscosity
            elif fluid.rheology == "bingham":
                mu = fluid.plastic_viscosity
            else:
                if U == 0:
                    raise SceneError("time.characteristic_velocity", None, "", raw=(
                        "scene error: time.characteristic_velocity: required key is missing "
                        f'(rheology "{fluid.rheology}" needs a reference shear rate U/H and gravity is zero)'))
                mu = fluid.consistency * (U / H) ** (fluid.flow_index - 1.0)
            nu = mu / density
            nu_lat = nu * dt / dx**2
            tau = 0.5 + 3.0 * nu_lat
        precision = scene.numerics.precision
        ghosted = math.prod(n + 2 for n in shape)
        per_cell = (Q * 2 * ITEMSIZE[precision] if fluid is not None else 0) + 1 + 2
        u_lat = U * dt / dx
        return cls(
            shape=shape, cells=math.prod(shape), dx=dx, dt=dt, dt_source=dtsrc, steps=steps,
            velocity_scale=U, velocity_source=usrc, length_scale=H, density=density, nu=nu,
            nu_lattice=nu_lat, tau=tau, collision=collision,
            gravity_lattice=tuple(gi * dt**2 / dx for gi in dom.gravity), u_lattice=u_lat,
            mach=u_lat * math.sqrt(3.0), hydrostatic_cells=hydro, precision=precision,
            memory_bytes=ghosted * per_cell)

    def to_dict(self) -> dict:
        """JSON-serialisable dict of all parameters (for run.json)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    # --- conversions (work on floats and numpy arrays alike)
    def _rho(self) -> float:
        if self.density is None:
            raise ValueError("dry scene: no fluid density for lattice <-> SI conversion")
        return self.density

    def time_si(self, step):
        """Simulated time (s) after step steps."""
        return step * self.dt

    def steps_for(self, t: float) -> int:
        """Steps needed to reach simulated time t (s), as for time.end."""
        return math.ceil(t / self.dt - 1e-9)

    def length_si(self, cells):
        return cells * self.dx

    def length_lattice(self, metres):
        return metres / self.dx

    def velocity_si(self, u_lat):
        """m/s from lattice velocity."""
        return u_lat * self.dx / self.dt

    def velocity_lattice(self, u_si):
        return u_si * self.dt / self.dx

    def acceleration_si(self, a_lat):
        """m/s^2 from lattice acceleration."""
        return a_lat * self.dx / self.dt**2

    def acceleration_lattice(self, a_si):
        return a_si * self.dt**2 / self.dx

    def density_si(self, rho_lat):
        """kg/m^3 from lattice density."""
        return rho_lat * self._rho()

    def density_lattice(self, rho_si):
        return rho_si / self._rho()

    def pressure_si(self, rho_lat):
        """Pa, relative to the reference (gas) pressure, from lattice density: (rho - 1)/3."""
        return (rho_lat - 1.0) / 3.0 * self._rho() * self.dx**2 / self.dt**2

    def density_from_pressure(self, p_si):
        """Lattice density that gives pressure p_si (Pa); inverse of pressure_si."""
        return 1.0 + 3.0 * p_si * self.dt**2 / (self._rho() * self.dx**2)

    def force_si(self, f_lat):
        """N from lattice force."""
        return f_lat * self._rho() * self.dx**4 / self.dt**2

    def force_lattice(self, f_si):
        return f_si * self.dt**2 / (self._rho() * self.dx**4)

    def torque_si(self, t_lat):
        """N m from lattice torque."""
        return t_lat * self._rho() * self.dx**5 / self.dt**2

    def torque_lattice(self, t_si):
        return t_si * self.dt**2 / (self._rho() * self.dx**5)

    def mass_si(self, m_lat):
        """kg from lattice mass."""
        return m_lat * self._rho() * self.dx**3

    def mass_lattice(self, m_si):
        return m_si / (self._rho() * self.dx**3)

    def viscosity_si(self, nu_lat):
        """Kinematic viscosity (m^2/s) from lattice viscosity."""
        return nu_lat * self.dx**2 / self.dt

    def viscosity_lattice(self, nu_si):
        """Lattice viscosity from kinematic viscosity (m^2/s)."""
        return nu_si * self.dt / self.dx**2

    def tau_of(self, nu_si):
        """Relaxation time for kinematic viscosity nu_si (m^2/s)."""
        return 0.5 + 3.0 * self.viscosity_lattice(nu_si)


@dataclass(frozen=True)
class Verdict:
    """One stability check: level "ok" | "warn" | "error", the quantity it is about, a message."""

    level: str
    key: str
    message: str


def _tau_verdicts(key: str, tau: float, collision: str) -> list[Verdict]:
    bgk = collision == "bgk"
    lo, warn, margin = (BGK_TAU_MIN, BGK_TAU_WARN, BGK_TAU_MARGIN) if bgk else (TRT_TAU_MIN, TRT_TAU_WARN, TRT_TAU_MARGIN)
    name, limit = collision.upper(), f"0.5 + {_e(margin)}"
    advice = "refine dx or raise time.dt (watch the Mach number)" + (', or use collision = "trt"' if bgk else "")
    if tau < lo:
        return [Verdict("error", key, f"{key} = {tau:.6g} is below the stable limit {limit} for {name}: {advice}")]
    out = []
    if tau < warn:
        out.append(Verdict("warn", key, f"{key} = {tau:.6g} is close to the stable limit {limit} for {name} "
                                        f"(below {warn:g}): expect noise; {advice}"))
    elif bgk and tau > BGK_TAU_ACCURACY:
        out.append(Verdict("warn", key, f"{key} = {tau:.6g} is above {BGK_TAU_ACCURACY:g} for BGK: the bounce-back "
                                        'wall position depends on tau; lower time.dt, coarsen dx, or use collision = "trt"'))
    else:
        out.append(Verdict("ok", key, f"{key} = {tau:.6g} (stable limit {limit} for {name})"))
    return out


PARTICLE_CELLS_MIN = 6  # cells across a coupled particle below which its drag is under-resolved


def _particle_resolution(scene, dx) -> list[Verdict]:
    """A warning for coupled particles under PARTICLE_CELLS_MIN cells across. Measured
    (tests/test_stability_extremes.py): a 3-cell sphere settles at 1.27 times the Stokes speed
    in a box 4 diameters wide, where the walls should slow it well below it; 6 and 12 cells
    across settle at 0.35-0.37 of Stokes in a box 3 diameters wide."""
    if not scene.has_particles:
        return []
    P = scene.particles
    ds = [q.diameter for q in P.particles]
    for g in P.groups:
        ds += list(g.psd.diameters if g.psd else (g.diameter,))
    if not ds or min(ds) / dx >= PARTICLE_CELLS_MIN:
        return []
    d = min(ds)
    return [Verdict("warn", "particles", f"the smallest particle is {d / dx:.3g} cells across (diameter {d:g} m, "
                                         f"dx = {dx:g} m): below {PARTICLE_CELLS_MIN} cells its drag is "
                                         f"under-resolved (a 3-cell sphere settles faster than Stokes' speed); "
                                         f"use domain.dx <= {d / PARTICLE_CELLS_MIN:.3g} m")]


def assess(params: LatticeParams, scene) -> list[Verdict]:
    """Stability verdicts for the lattice parameters of a scene (tau, Mach, compressibility).

    Dry scenes (no fluid) have no lattice limits: one "ok" verdict says so."""
    if scene.fluid is None:
        return [Verdict("ok", "fluid", "no fluid: dry granular run, no lattice stability limits apply")]
    fluid = scene.fluid
    out = _tau_verdicts("tau", params.tau, fluid.collision)
    if fluid.rheology != "newtonian":
        out += [v for v in _tau_verdicts("fluid.tau_min", fluid.tau_min, fluid.collision) if v.level != "ok"]
        if params.tau < fluid.tau_min or params.tau > fluid.tau_max:
            out.append(Verdict("warn", "tau", f"reference tau = {params.tau:.6g} is outside [fluid.tau_min, fluid.tau_max]"
                                              f" = [{fluid.tau_min:g}, {fluid.tau_max:g}]: the viscosity will be clipped"))
    elif fluid.les is not None and not fluid.tau_min <= params.tau <= fluid.tau_max:
        # LES: the local tau (molecular plus eddy) is clipped to [tau_min, tau_max] like a rheology's
        bound = "fluid.tau_min" if params.tau < fluid.tau_min else "fluid.tau_max"
        out.append(Verdict("warn", "tau", f"tau = {params.tau:.6g} is outside [fluid.tau_min, fluid.tau_max] = "
                                          f"[{fluid.tau_min:g}, {fluid.tau_max:g}]: with LES the relaxation time is "
                                          f"clipped, so the fluid runs at {bound} instead; set {bound} to admit it"))
    out += _particle_resolution(scene, params.dx)
    m, u, U = params.mach, params.u_lattice, params.velocity_scale
    detail = f"(u_lattice = U dt/dx = {u:.3g}, U = {U:.3g} m/s)"
    if m > MACH_MAX:
        out.append(Verdict("error", "mach", f"lattice Mach {m:.3g} exceeds the limit {MACH_MAX:g} {detail}: "
                                            "lower time.dt, or check time.characteristic_velocity"))
    elif m > MACH_WARN:
        out.append(Verdict("warn", "mach", f"lattice Mach {m:.3g} is above {MACH_WARN:g} {detail}: "
                                           "compressibility errors grow as Mach^2; lower time.dt"))
    else:
        out.append(Verdict("ok", "mach", f"lattice Mach {m:.3g} (limit {MACH_MAX:g})"))
    for face, spec in scene.boundary.items():
        if spec.type != "velocity":
            continue
        uw = _norm(spec.value) * params.dt / params.dx
        mw = uw * math.sqrt(3.0)
        key = f"boundary.{face}"
        if mw > MACH_MAX:
            out.append(Verdict("error", key, f"{key}: wall velocity {_norm(spec.value):.3g} m/s is lattice Mach {mw:.3g}, "
                                             f"above the limit {MACH_MAX:g}: lower time.dt"))
        elif mw > MACH_WARN:
            out.append(Verdict("warn", key, f"{key}: wall velocity is lattice Mach {mw:.3g}, above {MACH_WARN:g}: "
                                            "lower time.dt"))
    re_cell = u / params.nu_lattice if params.nu_lattice else math.inf
    if re_cell > CELL_RE_WARN:
        out.append(Verdict("warn", "cell_reynolds", (
            f"cell Reynolds number u_lattice / nu_lattice = {re_cell:.3g} is above {CELL_RE_WARN:g} {detail}: "
            "the grid does not resolve the viscous scale; expect a blow-up with TRT and a viscosity error of "
            "several percent with BGK; refine dx, or raise the viscosity")))
    g_per = [gi for gi, per in zip(params.gravity_lattice, scene.domain.periodic) if per]
    if scene.free_surface and any(g_per):
        fall = _norm(g_per) * params.steps  # lattice speed of a free fall through time.end
        if fall * math.sqrt(3.0) > MACH_MAX:
            out.append(Verdict("warn", "gravity", (
                f"gravity along a periodic axis: liquid falling freely along it for time.end would reach lattice "
                f"Mach {fall * math.sqrt(3.0):.3g} (limit {MACH_MAX:g}); unless walls or friction hold it, the run "
                "stops when it runs away: shorten time.end, lower time.dt, or close that axis")))
    h = 3.0 * _norm(params.gravity_lattice) * params.hydrostatic_cells
    detail = f"(H = {params.hydrostatic_cells:.6g} cells along gravity)"
    if h > HYDRO_MAX:
        out.append(Verdict("error", "gravity", f"hydrostatic density variation 3 |g_lattice| H = {h:.3g} exceeds "
                                               f"the limit {HYDRO_MAX:g} {detail}: the fluid is too compressible; lower time.dt"))
    elif h > HYDRO_WARN:
        out.append(Verdict("warn", "gravity", f"hydrostatic density variation 3 |g_lattice| H = {h:.3g} is above "
                                              f"{HYDRO_WARN:g} {detail}: pressure and mass are distorted; lower time.dt"))
    else:
        out.append(Verdict("ok", "gravity", f"hydrostatic density variation {h:.3g} (limit {HYDRO_MAX:g})"))
    return out


# --------------------------------------------------------------------------- memory per rank

# Resident memory of one rank besides the run's arrays: interpreter, numpy, numba and its
# compiled kernels, mpi4py/MPICH, h5py/HDF5. Measured here (max RSS of a 20-step `parlbm run`,
# 1 rank): tests/scenes/invariance.toml 236 MB (estimate 259 MB with this), jobs/scenes/
# dam_break.toml 309 MB (estimate 333 MB).
BASE_BYTES = 250_000_000
# The run's phases (parlbm.phases) and the parts of the estimate each allocates.
PHASE_PARTS = {"fluid": ("populations", "flags and boundary ids", "wall links", "fluid runs", "halo buffers"),
               "rheology": ("rheology (tau)",),
               "free surface": ("free surface", "free-surface halo buffers"),
               "granular": ("particles", "flags (snapshots)"),
               "coupling": ("coupling",)}


def particle_row_bytes(max_contacts: int = 24) -> int:
    """Bytes per row of the particle store (parlbm.particles.ParticleStore: the record, the
    second contact table) and of the DEM's per-row contact scratch (force, keys, partners per
    contact slot; contact counts and component lists)."""
    from parlbm.particles import ParticleStore

    mc = int(max_contacts)
    record = ParticleStore(mc, 1).record_dtype.itemsize
    return record + (4 + 8 * mc + 24 * mc) + (24 * mc + 8 * mc + 8 * mc) + 64


@dataclass
class MemoryEstimate:
    """Bytes of the largest rank's share of a run (largest block of the process grid).

    ``parts``: name -> bytes of the arrays that live through the run; ``transient``: the
    largest temporary peak on top of them (set-up, a snapshot or a checkpoint); ``base``: the
    process itself (BASE_BYTES). ``per_rank`` is their sum."""

    ranks: int
    dims: tuple
    block: tuple          # interior cells of the largest block
    parts: dict
    transient: int
    transient_source: str
    base: int = BASE_BYTES

    @property
    def persistent(self) -> int:
        return int(sum(self.parts.values()))

    @property
    def per_rank(self) -> int:
        return self.base + self.persistent + self.transient

    @property
    def phases(self) -> dict:
        """{phase: bytes of its arrays} (parlbm.phases names), the phases present only."""
        out = {}
        for ph, names in PHASE_PARTS.items():
            b = sum(self.parts.get(n, 0) for n in names)
            if any(n in self.parts for n in names):
                out[ph] = int(b)
        return out

    def summary(self, top=3) -> str:
        """The largest items, e.g. "populations 30.2 GB, free surface 12.1 GB, set-up 2.1 GB"."""
        items = sorted(self.parts.items(), key=lambda kv: -kv[1])[:top]
        items.append((self.transient_source, self.transient))
        return ", ".join(f"{k} {fmt_bytes(v)}" for k, v in items if v > 0)


def fmt_bytes(n) -> str:
    n = float(n)
    for unit, f in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= f:
            return f"{n / f:.3g} {unit}"
    return f"{n / 1e3:.3g} kB"


def particle_count(scene) -> int:
    """Particles the scene places (groups and explicit ones), without placing them."""
    if not scene.has_particles:
        return 0
    from parlbm.particles import _counts

    n = len(scene.particles.particles)
    for g in scene.particles.groups:
        dia = g.psd.diameters if g.psd else (g.diameter,)
        frac = g.psd.mass_fractions if g.psd else (1.0,)
        n += int(_counts(g, dia, frac).sum())
    return n


def coupling_bytes(scene, dx, G, touch) -> int:
    """The coupling phase's arrays on a block of G ghosted cells that `touch` particles (and
    periodic images) cover cells of (parlbm.coupling.Coupling): a particle id, a stamp, a
    density, a surface index and a mark per cell and the flags' flat copy (25 bytes per
    cell); the cell, surface, covered and re-owned lists, sized to the particles' bounding
    boxes of (d / dx + 2)^3 cells (72 bytes a cell of the bound; 45 on average, fitted on the
    coupled scenes); five links of 9 bytes per surface cell in two buffers (the links are
    merged from one into the other) and the touched cells of a build of all links (8 bytes,
    about two per surface cell, in a list that grows by doubling: 10 bytes, fitted). Within
    7% on 1, 2 and 3 ranks (tests/test_memory.py)."""
    P = scene.particles
    box = area = 0.0
    n = 0
    for g in P.groups:
        dia = np.asarray(g.psd.diameters if g.psd else (g.diameter,), float)
        frac = np.asarray(g.psd.mass_fractions if g.psd else (1.0,), float)
        box += float(np.sum(frac * (np.floor(dia / dx) + 2.0) ** 3))
        area += float(np.sum(frac * dia ** 2))
        n += 1
    for q in P.particles:
        box += (math.floor(q.diameter / dx) + 2.0) ** 3
        area += q.diameter ** 2
        n += 1
    n = max(n, 1)
    surface = touch * math.pi * (area / n) / dx ** 2
    return int(25 * G + 45 * touch * box / n + (5 * 18 + 10) * surface)


def particle_rows(scene, cuts, dx) -> tuple[int, int]:
    """Rows of the particle store of the most loaded block after the first step: it starts at
    its even share n / ranks + 64, grows to hold the particles it owns (each group's count
    spread evenly over its box, explicit particles where they are) and doubles when its
    ghosts (particles within a largest diameter (two bounding radii) beyond its faces, periodic images
    included) first outgrow it
    (parlbm.particles.ParticleStore.reserve). Blocks from the process grid's cuts (cells).
    Returns (rows, the largest number of particles, periodic images included, whose centre
    lies within half a largest diameter and a cell of a block: those that cover its cells)."""
    import itertools

    from parlbm.particles import _counts

    P = scene.particles
    ranks = math.prod(len(c) - 1 for c in cuts)
    groups, dmax = [], 0.0
    for g in P.groups:
        dia = g.psd.diameters if g.psd else (g.diameter,)
        frac = g.psd.mass_fractions if g.psd else (1.0,)
        lo, hi = np.asarray(g.region.min, float), np.asarray(g.region.max, float)
        groups.append((int(_counts(g, dia, frac).sum()), lo, hi))
        dmax = max(dmax, max(dia))
    dmax = max([dmax] + [q.diameter for q in P.particles])
    n = particle_count(scene)

    def share(blo, bhi):
        out = 0.0
        for cnt, lo, hi in groups:
            ext = np.maximum(hi - lo, 1e-300)
            out += cnt * float(np.prod(np.clip((np.minimum(hi, bhi) - np.maximum(lo, blo)) / ext, 0.0, 1.0)))
        for q in P.particles:
            out += float(np.all((np.asarray(q.position) >= blo) & (np.asarray(q.position) < bhi)))
        return out

    best, best_touch = 0, 0.0
    for idx in itertools.product(*(range(len(c) - 1) for c in cuts)):
        blo = np.array([cuts[a][i] * dx for a, i in enumerate(idx)])
        bhi = np.array([cuts[a][i + 1] * dx for a, i in enumerate(idx)])
        own = share(blo, bhi)
        ghosts, touch = -own, 0.0  # the particles in reach of the block, periodic images included
        for shift in itertools.product(*(((-1, 0, 1) if scene.domain.periodic[a] else (0,)) for a in range(3))):
            off = np.array(shift) * np.array(scene.domain.size, float)
            ghosts += share(blo - dmax + off, bhi + dmax + off)
            touch += share(blo - 0.5 * dmax - dx + off, bhi + 0.5 * dmax + dx + off)  # reach its ghosted cells
        rows = n // ranks + 64
        if own > rows:
            rows = max(math.ceil(own), 2 * rows)
        if own + ghosts > rows:
            rows = max(math.ceil(own + ghosts), 2 * rows)
        best, best_touch = max(best, rows), max(best_touch, touch)
    return best, int(math.ceil(best_touch))


def memory_estimate(scene, params: LatticeParams, ranks: int = 1, dims="auto") -> MemoryEstimate:
    """Memory of the largest rank of a run on ``ranks`` ranks with process grid ``dims``
    ("auto" or (px, py, pz)). Counts every array the run allocates per cell of the ghosted
    block (populations, flags, boundary ids, rheology, free surface, halo buffers, wall links),
    the particle records and the largest temporary peak. Raises ValueError for a process grid
    that does not fit the ranks or the lattice. Not collective."""
    from decomposition.cartesian import ProcessGrid
    from parlbm.balancer import grid_for

    zcap = None
    if dims == scene.parallel.grid:  # the run's own grid and z capacity (a load balancer's)
        dims, zcap = grid_for(scene, ranks, params.shape)
    grid = ProcessGrid.geometry(ranks, 0, params.shape, scene.domain.periodic, dims)
    block = tuple(-(-n // p) for n, p in zip(params.shape, grid.dims))  # the largest block
    ghosted = tuple(n + 2 for n in block)
    G, L = math.prod(ghosted), math.prod(block)
    GS = G if zcap is None else ghosted[0] * ghosted[1] * (zcap + 2)  # the populations' copy stride
    shell = G - L
    isz = ITEMSIZE[params.precision]
    parts = {}
    fluid = scene.fluid
    transient, source = 0, "set-up"
    if fluid is not None:
        parts["populations"] = 2 * Q * GS * isz
        if zcap is not None:  # the buffer's planes for the offset of each block (parlbm.fluid.Fluid.z_offset)
            parts["populations"] += ghosted[0] * ghosted[1] * params.shape[2] * isz
        parts["flags and boundary ids"] = 3 * G
        # wall links: 5 per cell next to a wall or an obstacle (~70 bytes each: 6 int64
        # columns, the no-slip runs, the free-slip and obstacle tables)
        wall_cells = 0
        for a in range(3):
            if not scene.domain.periodic[a]:
                wall_cells += 2 * math.prod(block[b] for b in range(3) if b != a) / grid.dims[a]
        for o in scene.obstacles:
            r = o.region
            if r.shape == "box":
                e = [hi - lo for lo, hi in zip(r.min, r.max)]
                area = 2 * (e[0] * e[1] + e[1] * e[2] + e[0] * e[2])
            elif r.shape == "sphere":
                area = 4 * math.pi * r.radius ** 2
            else:
                area = 2 * math.pi * r.radius * (r.radius + (r.height or 0.0))
            wall_cells += area / params.dx ** 2 / ranks
        parts["wall links"] = int(5 * 70 * min(wall_cells, L))
        parts["fluid runs"] = 2 * 8 * (ghosted[1] * ghosted[2] * 2)
        if fluid.rheology != "newtonian":
            parts["rheology (tau)"] = 8 * G
        # halo buffers (faces with another rank beyond): 5 populations
        # cross a face, both copies, send + receive
        face = 0  # faces with another rank beyond (a periodic wrap onto the same rank copies in place)
        inner = 0  # the same faces' interior cells (what the selected exchanges index)
        for a in range(3):
            if grid.dims[a] > 1:  # an end block of a non-periodic axis has one, a middle one two
                sides = 2 if scene.domain.periodic[a] or grid.dims[a] > 2 else 1
                face += sides * math.prod(ghosted[b] for b in range(3) if b != a)
                inner += sides * math.prod(ghosted[b] - 2 for b in range(3) if b != a)
        parts["halo buffers"] = 2 * 2 * 5 * face * isz
        if scene.free_surface:
            # mass, phi, share, momentum (4), wall_dm, rho_in: float64; six int64 cell lists,
            # the run buffers (G/2 each), flag_tmp, band_mark, mark_new
            parts["free surface"] = (3 + 2) * 8 * G + 4 * 8 * GS + 6 * 8 * G + 2 * 8 * (G // 2) + 3 * G
            # send + receive per face cell: flag, mass, fill (set-up and restart); the
            # step's selected exchanges, buffer and cell index each: moments for new
            # interface cells (index + 4), interface mass and fill (2), shares (1); both
            # population copies whole (the exchange after a restart), the tau of a rheology
            tau = 8 if fluid.rheology != "newtonian" or fluid.les is not None else 0
            selected = (5 + 2 + 1) * 8 + 3 * 8
            # a periodic wrap onto the same rank: the selected exchanges keep the cell
            # indices of its images (source and ghost, three exchanges)
            local = sum(2 * math.prod(ghosted[b] - 2 for b in range(3) if b != a) for a in range(3)
                        if scene.domain.periodic[a] and grid.dims[a] == 1)
            parts["free-surface halo buffers"] = (2 * face * (1 + 2 * 8 + 2 * Q * isz + tau) + 2 * inner * selected
                                                  + 3 * 2 * 8 * local)
        # set-up: fill fraction, liquid depth, initial density (float64), solid mask, gas masks
        setup = (3 * 8 + 3) * G if scene.free_surface else (2 * 8 + 1 + 8) * G
        # a snapshot: density and velocity moments, the SI copies of the fields written
        field_bytes = {"fill": 8, "flag": 2, "velocity": 48, "density": 16, "pressure": 16, "viscosity": 24,
                       "shear_rate": 16}
        snap = (32 + sum(field_bytes.get(f, 8) for f in scene.output.fields)) * L
        ckpt = (Q * isz + (2 * 8 + 1 if scene.free_surface else 0)) * L
        transient, source = max((setup, "set-up"), (snap, "snapshot"), (ckpt, "checkpoint"))
    elif "flag" in scene.output.fields:
        parts["flags (snapshots)"] = 4 * G
    n = particle_count(scene)
    if n:
        rows, touch = particle_rows(scene, grid.cuts, params.dx)
        parts["particles"] = particle_row_bytes() * rows
        if fluid is not None:
            parts["coupling"] = coupling_bytes(scene, params.dx, G, touch)
    return MemoryEstimate(ranks=int(ranks), dims=tuple(grid.dims), block=block, parts=parts,
                          transient=int(transient), transient_source=source)
