"""TOML scene -> validated, frozen scene objects (SI units).

`load_scene(path, overrides)` reads a scene file, applies `--set KEY=VALUE` overrides to the
raw dict and validates the result into frozen dataclasses. Every problem raises a
`SceneError` whose message names the key path, the value and the rule, e.g.

    scene error: fluid.viscosity = -0.001: must be > 0

Overrides go through exactly the same rules as the file (they are applied before validation).
`Scene.raw` is the resolved dict (defaults filled in, JSON-serialisable) for run.json;
`scene_from_dict(scene.raw)` gives the same scene back.

Not collective: every rank reads and validates the scene on its own (same input, same answer).
"""
from __future__ import annotations

import copy
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from parlbm.errors import SceneError

Vec3 = tuple[float, float, float]

RHEOLOGIES = {
    "newtonian": ("viscosity",),
    "bingham": ("plastic_viscosity", "yield_stress"),
    "herschel_bulkley": ("consistency", "flow_index", "yield_stress"),
    "power_law": ("consistency", "flow_index"),
}
RHEOLOGY_KEYS = ("viscosity", "plastic_viscosity", "yield_stress", "consistency", "flow_index")
COLLISIONS = ("bgk", "trt")
BOUNDARY_TYPES = ("no_slip", "free_slip", "periodic", "velocity", "pressure", "outflow")
FACES = ("x_min", "x_max", "y_min", "y_max", "z_min", "z_max")
AXES = "xyz"
FILL_SHAPES = {
    "box": ("shape", "min", "max"),
    "cylinder": ("shape", "base", "radius", "height"),
    "cone": ("shape", "base", "radius", "height"),
    "sphere": ("shape", "center", "radius"),
}
OBSTACLE_SHAPES = {
    "box": ("name", "shape", "min", "max"),
    "cylinder": ("name", "shape", "base", "axis", "radius", "height"),
    "sphere": ("name", "shape", "center", "radius"),
}
PARTICLE_SHAPES = ("sphere", "tetrahedron", "clump")
PLACEMENTS = ("lattice", "random")
PRECISIONS = ("float64", "float32")
COMPRESSIONS = ("none", "gzip")
OUTPUT_FIELDS = ("fill", "flag", "velocity", "density", "pressure", "viscosity", "shear_rate")
LES_MODELS = ("smagorinsky",)
DEFAULT_GRAVITY = [0.0, 0.0, -9.81]
TRT_MAGIC = 3.0 / 16.0  # Lambda = 3/16: bounce-back wall exactly half-way, independent of tau
PSD_TOLERANCE = 1e-9  # mass fractions must sum to 1 within this
CELL_TOLERANCE = 1e-6  # size/dx must be a whole number within this, relative


# ----------------------------------------------------------------------------- dataclasses


@dataclass(frozen=True)
class Domain:
    """Box from the origin: size (m), lattice spacing dx (m), periodic axes, gravity (m/s^2)."""

    size: Vec3
    dx: float
    periodic: tuple[bool, bool, bool]
    gravity: Vec3


@dataclass(frozen=True)
class Time:
    """end (s); dt (s) or None to choose it from characteristic_velocity (m/s) or sqrt(2 g H)."""

    end: float
    dt: float | None = None
    characteristic_velocity: float | None = None


@dataclass(frozen=True)
class Region:
    """A geometric region in SI units.

    shape "box": min, max. "sphere": center, radius. "cylinder"/"cone": base (centre of the
    base disc), radius, height, along `direction` (unit vector): for obstacles it is the named
    `axis`; for fill regions it is opposite to gravity (+z if gravity is zero).
    """

    shape: str
    min: Vec3 | None = None
    max: Vec3 | None = None
    center: Vec3 | None = None
    base: Vec3 | None = None
    radius: float | None = None
    height: float | None = None
    axis: str | None = None
    direction: Vec3 | None = None

    def bounds(self) -> tuple[Vec3, Vec3]:
        """Axis-aligned bounding box (lo, hi) in m."""
        if self.shape == "box":
            return self.min, self.max
        if self.shape == "sphere":
            r = self.radius
            return tuple(c - r for c in self.center), tuple(c + r for c in self.center)
        top = tuple(b + self.height * a for b, a in zip(self.base, self.direction))
        ext = tuple(self.radius * math.sqrt(max(0.0, 1.0 - a * a)) for a in self.direction)
        lo = tuple(min(b, t) - e for b, t, e in zip(self.base, top, ext))
        hi = tuple(max(b, t) + e for b, t, e in zip(self.base, top, ext))
        return lo, hi


@dataclass(frozen=True)
class Les:
    """Large-eddy model: Smagorinsky with constant cs."""

    model: str = "smagorinsky"
    cs: float = 0.1


@dataclass(frozen=True)
class Fluid:
    """Liquid phase. Only the parameters of the chosen rheology are set (others None).

    tau_min/tau_max (lattice units) clip the local relaxation time of non-Newtonian rheologies.
    fill: initial liquid bodies; empty means the whole domain (less solids) is liquid.
    """

    density: float
    rheology: str
    collision: str
    viscosity: float | None = None
    plastic_viscosity: float | None = None
    yield_stress: float | None = None
    consistency: float | None = None
    flow_index: float | None = None
    les: Les | None = None
    tau_min: float = 0.505
    tau_max: float = 5.0
    trt_magic: float = TRT_MAGIC
    fill: tuple[Region, ...] = ()


@dataclass(frozen=True)
class Face:
    """One domain face: type (no_slip | free_slip | periodic | velocity | pressure | outflow);
    value: velocity (m/s, 3-tuple) or pressure (Pa, float); None for the other types."""

    type: str
    value: Vec3 | float | None = None


@dataclass(frozen=True)
class Obstacle:
    """A named static solid (box, cylinder or sphere); its force is reported."""

    name: str
    region: Region


@dataclass(frozen=True)
class Material:
    """DEM material: density (kg/m^3), young_modulus (Pa), poisson_ratio, restitution, friction."""

    name: str
    density: float
    young_modulus: float
    poisson_ratio: float = 0.3
    restitution: float = 0.5
    friction: float = 0.5


@dataclass(frozen=True)
class Psd:
    """Particle size distribution: diameters (m) and their mass fractions (sum 1)."""

    diameters: tuple[float, ...]
    mass_fractions: tuple[float, ...]


@dataclass(frozen=True)
class Group:
    """Particles placed in a box region. One of diameter/psd and one of count/volume_fraction is
    set. Clumps: components are [x, y, z, r] spheres relative to the clump reference point."""

    material: str
    shape: str
    region: Region
    placement: str = "lattice"
    seed: int = 0
    diameter: float | None = None
    psd: Psd | None = None
    count: int | None = None
    volume_fraction: float | None = None
    components: tuple[tuple[float, float, float, float], ...] | None = None


@dataclass(frozen=True)
class Particle:
    """One explicit spherical particle."""

    position: Vec3
    diameter: float
    material: str
    velocity: Vec3 = (0.0, 0.0, 0.0)
    angular_velocity: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Particles:
    """The DEM phase: materials, groups and explicit particles."""

    materials: tuple[Material, ...]
    groups: tuple[Group, ...] = ()
    particles: tuple[Particle, ...] = ()
    relax_overlaps: bool = False  # push overlapping particles apart before the run (else refuse)
    relaxed: str | None = None    # what the relaxation did (a line for the user), if it moved any

    def material(self, name: str) -> Material:
        """The material called name."""
        return next(m for m in self.materials if m.name == name)


@dataclass(frozen=True)
class Output:
    """Output schedule (s of simulated time) and content."""

    every: float
    fields: tuple[str, ...]
    particles: bool
    checkpoint_every: float | None = None
    series_every: float | None = None
    region: Region | None = None
    stride: int = 1
    precision: str = "float64"
    compression: str = "none"
    compression_level: int = 4
    report: bool = False  # write DIR/report/ (parlbm.report) at the end of the run

    def region_cells(self, dx: float, shape) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """Global cell box [lo, hi) of the cells whose centres lie in output.region (all
        cells without a region); the same rule scene validation checks."""
        return _region_cells(self.region, dx, shape)


def _region_cells(region, dx, shape):
    if region is None:
        return (0, 0, 0), tuple(int(n) for n in shape)
    eps = 1e-9
    lo = tuple(max(0, math.ceil(m / dx - 0.5 - eps)) for m in region.min)
    hi = tuple(min(int(n), math.floor(m / dx - 0.5 + eps) + 1) for m, n in zip(region.max, shape))
    return lo, hi


@dataclass(frozen=True)
class Balance:
    """Dynamic load balance: check every `every` steps, re-split when max/mean > threshold."""

    every: int = 200
    threshold: float = 1.15
    capacity: float = 2.0  # z planes a block may hold, in units of the equal split's (memory)


@dataclass(frozen=True)
class Parallel:
    """Process grid ("auto" or (px, py, pz)) and load balancing (None: off)."""

    grid: str | tuple[int, int, int] = "auto"
    balance: Balance | None = None


@dataclass(frozen=True)
class Numerics:
    """Population storage precision."""

    precision: str = "float64"


@dataclass(frozen=True)
class Scene:
    """A validated scene. boundary maps each of the six faces (x_min ... z_max) to a Face."""

    name: str
    domain: Domain
    time: Time
    fluid: Fluid | None
    boundary: dict[str, Face]
    wall_material: str | None
    obstacles: tuple[Obstacle, ...]
    particles: Particles | None
    output: Output
    parallel: Parallel
    numerics: Numerics
    description: str | None = None
    raw: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def has_fluid(self) -> bool:
        """There is a liquid phase ([fluid] section)."""
        return self.fluid is not None

    @property
    def free_surface(self) -> bool:
        """The liquid starts as fill regions (whether gas remains is decided from geometry)."""
        return self.fluid is not None and bool(self.fluid.fill)

    @property
    def has_particles(self) -> bool:
        """There are DEM particles to place (groups or explicit particles)."""
        return self.particles is not None and bool(self.particles.groups or self.particles.particles)


# ----------------------------------------------------------------------------- errors


def _show(v) -> str:
    """A value as the user would write it in TOML (short)."""
    if isinstance(v, bool):
        s = "true" if v else "false"
    elif isinstance(v, str):
        s = '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    elif isinstance(v, float):
        s = f"{v:g}"
    elif isinstance(v, (list, tuple)):
        s = "[" + ", ".join(_show(x) for x in v) + "]"
    elif isinstance(v, dict):
        s = "{" + ", ".join(f"{k} = {_show(x)}" for k, x in v.items()) + "}"
    else:
        s = str(v)
    return s if len(s) <= 120 else s[:117] + "..."


def _fail(path: str, value, rule: str):
    raise SceneError(path, value, rule, raw=f"scene error: {path} = {_show(value)}: {rule}")


def _missing(path: str, note: str = ""):
    raise SceneError(path, None, "required key is missing", raw=f"scene error: {path}: required key is missing{note}")


def _join(path: str, key) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


# ----------------------------------------------------------------------------- typed getters

_REQUIRED = object()


def _keys(d: dict, path: str, allowed, what: str = ""):
    """Refuse keys of d not in allowed."""
    for k, v in d.items():
        if k not in allowed:
            _fail(_join(path, k), v, f"unknown key (allowed{what}: {', '.join(allowed)})")


def _take(d: dict, path: str, key: str, default):
    """The value of d[key]; a missing key gets default (written into d), or is an error."""
    if key not in d:
        if default is _REQUIRED:
            _missing(_join(path, key))
        if default is None:
            return None
        d[key] = copy.deepcopy(default)
    return d[key]


def _bounds_rule(gt, ge, lt, le) -> str:
    parts = [f"{op} {b:g}" for op, b in ((">", gt), (">=", ge), ("<", lt), ("<=", le)) if b is not None]
    return "must be " + " and ".join(parts)


def _check_num(v, p, gt=None, ge=None, lt=None, le=None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        _fail(p, v, "must be a number")
    if not math.isfinite(v):
        _fail(p, v, "must be a finite number")
    if (gt is not None and not v > gt) or (ge is not None and not v >= ge) or \
            (lt is not None and not v < lt) or (le is not None and not v <= le):
        _fail(p, v, _bounds_rule(gt, ge, lt, le))
    return float(v)


def _num(d, path, key, default=_REQUIRED, **bounds) -> float | None:
    v = _take(d, path, key, default)
    return None if v is None else _check_num(v, _join(path, key), **bounds)


def _int(d, path, key, default=_REQUIRED, ge=None) -> int | None:
    v = _take(d, path, key, default)
    if v is None:
        return None
    p = _join(path, key)
    if isinstance(v, bool) or not isinstance(v, int):
        _fail(p, v, "must be an integer")
    if ge is not None and v < ge:
        _fail(p, v, f"must be >= {ge}")
    return v


def _str(d, path, key, default=_REQUIRED, choices=None) -> str | None:
    v = _take(d, path, key, default)
    if v is None:
        return None
    p = _join(path, key)
    if not isinstance(v, str):
        _fail(p, v, "must be a string")
    if choices is not None and v not in choices:
        _fail(p, v, f"must be one of: {', '.join(choices)}")
    return v


def _bool(d, path, key, default=_REQUIRED) -> bool:
    v = _take(d, path, key, default)
    if not isinstance(v, bool):
        _fail(_join(path, key), v, "must be a boolean")
    return v


def _vec3(d, path, key, default=_REQUIRED) -> Vec3 | None:
    v = _take(d, path, key, default)
    if v is None:
        return None
    if not (isinstance(v, list) and len(v) == 3 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)):
        _fail(_join(path, key), v, "must be a list of 3 numbers")
    return tuple(float(x) for x in v)


def _table(d, path, key, default=_REQUIRED) -> dict | None:
    v = _take(d, path, key, default)
    if v is None:
        return None
    if not isinstance(v, dict):
        _fail(_join(path, key), v, "must be a table")
    return v


def _tables(d, path, key) -> list[dict]:
    """An optional array of tables ([[key]]); [] if absent (not written into d)."""
    if key not in d:
        return []
    v = d[key]
    if not (isinstance(v, list) and all(isinstance(t, dict) for t in v)):
        _fail(_join(path, key), v, f"must be a list of tables ([[{_join(path, key)}]])")
    return v


def _choice_list(d, path, key, default, choices) -> tuple[str, ...]:
    v = _take(d, path, key, default)
    p = _join(path, key)
    if not (isinstance(v, list) and all(isinstance(x, str) for x in v)):
        _fail(p, v, "must be a list of strings")
    for i, x in enumerate(v):
        if x not in choices:
            _fail(_join(p, i), x, f"must be one of: {', '.join(choices)}")
    return tuple(v)


# ----------------------------------------------------------------------------- sections


def _domain(root) -> Domain:
    d = _table(root, "", "domain")
    _keys(d, "domain", ("size", "dx", "periodic", "gravity"))
    size = _vec3(d, "domain", "size")
    for i, s in enumerate(size):
        _check_num(s, f"domain.size[{i}]", gt=0)
    dx = _num(d, "domain", "dx", gt=0)
    if dx > min(size):
        _fail("domain.dx", dx, f"must be <= the smallest domain size ({min(size):g} m)")
    for i, s in enumerate(size):
        n = s / dx
        if abs(n - round(n)) > CELL_TOLERANCE * n:
            _fail(f"domain.size[{i}]", s, f"not a whole number of cells of dx = {dx:g} ({n:.6g} cells)")
    periodic = _take(d, "domain", "periodic", [False, False, False])
    if not (isinstance(periodic, list) and len(periodic) == 3 and all(isinstance(x, bool) for x in periodic)):
        _fail("domain.periodic", periodic, "must be a list of 3 booleans")
    gravity = _vec3(d, "domain", "gravity", DEFAULT_GRAVITY)
    return Domain(size, dx, tuple(periodic), gravity)


def _time(root) -> Time:
    t = _table(root, "", "time")
    _keys(t, "time", ("end", "dt", "characteristic_velocity"))
    return Time(end=_num(t, "time", "end", gt=0), dt=_num(t, "time", "dt", None, gt=0),
                characteristic_velocity=_num(t, "time", "characteristic_velocity", None, gt=0))


def _inside(value: float, p: str, axis: int, dom: Domain):
    """Refuse a coordinate outside [0, size] (tolerance 1e-9 of the size)."""
    s = dom.size[axis]
    if value < -1e-9 * s or value > s * (1 + 1e-9):
        _fail(p, value, f"outside the domain (0 <= {AXES[axis]} <= {s:g} m)")


def _point_inside(v: Vec3, p: str, dom: Domain):
    for i, x in enumerate(v):
        _inside(x, f"{p}[{i}]", i, dom)


def _box(d, path, dom: Domain) -> tuple[Vec3, Vec3]:
    """min, max of a box inside the domain with min < max on every axis."""
    lo, hi = _vec3(d, path, "min"), _vec3(d, path, "max")
    _point_inside(lo, _join(path, "min"), dom)
    _point_inside(hi, _join(path, "max"), dom)
    for i in range(3):
        if not hi[i] > lo[i]:
            _fail(f"{path}.max[{i}]", hi[i], f"must be > min[{i}] = {lo[i]:g}")
    return lo, hi


def _region(d, path, dom: Domain, shapes: dict, direction: Vec3 | None = None) -> Region:
    """A fill region or obstacle of one of `shapes` (shape -> allowed keys).

    Boxes must lie inside the domain; spheres, cylinders and cones must have their centre or
    base inside it (they may reach out of it: the outside part is clipped)."""
    shape = _str(d, path, "shape", choices=tuple(shapes))
    _keys(d, path, shapes[shape], f' for shape "{shape}"')
    if shape == "box":
        lo, hi = _box(d, path, dom)
        return Region("box", min=lo, max=hi)
    radius = _num(d, path, "radius", gt=0)
    if shape == "sphere":
        center = _vec3(d, path, "center")
        _point_inside(center, _join(path, "center"), dom)
        return Region("sphere", center=center, radius=radius)
    base = _vec3(d, path, "base")
    _point_inside(base, _join(path, "base"), dom)
    height = _num(d, path, "height", gt=0)
    axis = None
    if "axis" in shapes[shape]:
        axis = _str(d, path, "axis", choices=("x", "y", "z"))
        direction = tuple(1.0 if AXES[i] == axis else 0.0 for i in range(3))
    return Region(shape, base=base, radius=radius, height=height, axis=axis, direction=direction)


def _up(gravity: Vec3) -> Vec3:
    """Unit vector opposite to gravity (+z when gravity is zero)."""
    g = math.sqrt(sum(x * x for x in gravity))
    return (0.0, 0.0, 1.0) if g == 0 else tuple(-x / g for x in gravity)


def _fluid(root, dom: Domain) -> Fluid | None:
    f = _table(root, "", "fluid", None)
    if f is None:
        return None
    allowed = ("density", "rheology") + RHEOLOGY_KEYS + (
        "collision", "les", "tau_min", "tau_max", "trt_magic", "fill")
    _keys(f, "fluid", allowed)
    density = _num(f, "fluid", "density", gt=0)
    rheology = _str(f, "fluid", "rheology", "newtonian", choices=tuple(RHEOLOGIES))
    needs = RHEOLOGIES[rheology]
    for k in RHEOLOGY_KEYS:
        if k in f and k not in needs:
            _fail(f"fluid.{k}", f[k], f'not a parameter of rheology "{rheology}" (it takes: {", ".join(needs)})')
    params = {}
    for k in needs:
        if k not in f:
            _missing(f"fluid.{k}", f' (rheology "{rheology}" needs {", ".join(needs)})')
        params[k] = _num(f, "fluid", k, ge=0) if k == "yield_stress" else _num(f, "fluid", k, gt=0)
    collision = _str(f, "fluid", "collision", "trt", choices=COLLISIONS)
    les = None
    lt = _table(f, "fluid", "les", None)
    if lt is not None:
        _keys(lt, "fluid.les", ("model", "cs"))
        les = Les(_str(lt, "fluid.les", "model", "smagorinsky", choices=LES_MODELS),
                  _num(lt, "fluid.les", "cs", 0.1, gt=0))
    tau_min = _num(f, "fluid", "tau_min", 0.505, gt=0.5)
    tau_max = _num(f, "fluid", "tau_max", max(5.0, tau_min + 1.0), gt=tau_min)
    magic = _num(f, "fluid", "trt_magic", TRT_MAGIC, gt=0)
    fill = tuple(_region(t, f"fluid.fill[{i}]", dom, FILL_SHAPES, _up(dom.gravity))
                 for i, t in enumerate(_tables(f, "fluid", "fill")))
    return Fluid(density=density, rheology=rheology, collision=collision, les=les, tau_min=tau_min,
                 tau_max=tau_max, trt_magic=magic, fill=fill, **params)


def _boundary(root, dom: Domain, materials: tuple[str, ...]) -> tuple[dict[str, Face], str | None]:
    b = _table(root, "", "boundary", {})
    _keys(b, "boundary", FACES + ("material",))
    faces = {}
    for n, face in enumerate(FACES):
        axis, p = n // 2, f"boundary.{face}"
        periodic = dom.periodic[axis]
        v = _take(b, "boundary", face, "periodic" if periodic else "no_slip")
        value = None
        if isinstance(v, str):
            kind = _str(b, "boundary", face, choices=BOUNDARY_TYPES)
            if kind in ("velocity", "pressure"):
                _fail(p, v, f'type "{kind}" needs a value: write {{ type = "{kind}", value = ... }}')
        elif isinstance(v, dict):
            _keys(v, p, ("type", "value"))
            kind = _str(v, p, "type", choices=BOUNDARY_TYPES)
            if kind == "velocity":
                value = _vec3(v, p, "value")
            elif kind == "pressure":
                value = _num(v, p, "value")
            elif "value" in v:
                _fail(f"{p}.value", v["value"], 'only for type "velocity" or "pressure"')
        else:
            _fail(p, v, "must be a string or a table { type = ..., value = ... }")
        if periodic and kind != "periodic":
            _fail(p, v, f'must be "periodic" or absent, because domain.periodic[{axis}] = true')
        if kind == "periodic" and not periodic:
            _fail(p, v, f"domain.periodic[{axis}] is false; set it to true for a periodic axis")
        faces[face] = Face(kind, value)
    material = _str(b, "boundary", "material", materials[0] if materials else None)
    if material is not None and material not in materials:
        _fail("boundary.material", material,
              f"must name a particles.material (defined: {', '.join(materials) or 'none'})")
    return faces, material


def _obstacles(root, dom: Domain) -> tuple[Obstacle, ...]:
    out, seen = [], {}
    for i, t in enumerate(_tables(root, "", "obstacle")):
        p = f"obstacle[{i}]"
        name = _str(t, p, "name")
        if name in seen:
            _fail(f"{p}.name", name, f"duplicate name (also obstacle[{seen[name]}])")
        seen[name] = i
        out.append(Obstacle(name, _region(t, p, dom, OBSTACLE_SHAPES)))
    return tuple(out)


def _materials(pt) -> tuple[Material, ...]:
    if "material" not in pt:
        _missing("particles.material", " (at least one [[particles.material]])")
    out, seen = [], {}
    for i, m in enumerate(_tables(pt, "particles", "material")):
        p = f"particles.material[{i}]"
        _keys(m, p, ("name", "density", "young_modulus", "poisson_ratio", "restitution", "friction"))
        name = _str(m, p, "name")
        if name in seen:
            _fail(f"{p}.name", name, f"duplicate name (also particles.material[{seen[name]}])")
        seen[name] = i
        out.append(Material(
            name, _num(m, p, "density", gt=0), _num(m, p, "young_modulus", gt=0),
            _num(m, p, "poisson_ratio", 0.3, ge=0, lt=0.5), _num(m, p, "restitution", 0.5, gt=0, le=1),
            _num(m, p, "friction", 0.5, ge=0)))
    if not out:
        _missing("particles.material", " (at least one [[particles.material]])")
    return tuple(out)


def _material_ref(d, p, names):
    name = _str(d, p, "material")
    if name not in names:
        _fail(f"{p}.material", name, f"must name a particles.material (defined: {', '.join(names)})")
    return name


def _one_of(d, p, a, b):
    """Exactly one of keys a, b must be present."""
    if a in d and b in d:
        _fail(f"{p}.{b}", d[b], f"give exactly one of {a}, {b} ({a} is also set)")
    if a not in d and b not in d:
        _missing(f"{p}.{a}", f" (give exactly one of {a}, {b})")


def _psd(d, p) -> Psd:
    t = _table(d, p, "psd")
    p = f"{p}.psd"
    _keys(t, p, ("diameters", "mass_fractions"))
    lists = []
    for k in ("diameters", "mass_fractions"):
        v = _take(t, p, k, _REQUIRED)
        if not (isinstance(v, list) and v and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
            _fail(f"{p}.{k}", v, "must be a non-empty list of numbers")
        bounds = {"gt": 0} if k == "diameters" else {"ge": 0, "le": 1}
        for i, x in enumerate(v):
            _check_num(x, f"{p}.{k}[{i}]", **bounds)
        lists.append(tuple(float(x) for x in v))
    dia, frac = lists
    if len(frac) != len(dia):
        _fail(f"{p}.mass_fractions", t["mass_fractions"],
              f"must have one entry per diameter ({len(frac)} != {len(dia)})")
    if abs(sum(frac) - 1.0) > PSD_TOLERANCE:
        _fail(f"{p}.mass_fractions", t["mass_fractions"], f"must sum to 1 (sum = {sum(frac):.12g})")
    return Psd(dia, frac)


def _group(g, p, dom: Domain, names) -> Group:
    _keys(g, p, ("material", "shape", "diameter", "psd", "count", "volume_fraction", "region",
                 "placement", "seed", "components"))
    material = _material_ref(g, p, names)
    shape = _str(g, p, "shape", "sphere", choices=PARTICLE_SHAPES)
    components = None
    if shape == "clump":
        c = _take(g, p, "components", _REQUIRED)
        if not (isinstance(c, list) and c and all(
                isinstance(s, list) and len(s) == 4 and all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in s)
                for s in c)):
            _fail(f"{p}.components", c, "must be a non-empty list of [x, y, z, r] (4 numbers each)")
        for i, s in enumerate(c):
            _check_num(s[3], f"{p}.components[{i}][3]", gt=0)
        components = tuple(tuple(float(x) for x in s) for s in c)
    elif "components" in g:
        _fail(f"{p}.components", g["components"], 'only for shape = "clump"')
    _one_of(g, p, "diameter", "psd")
    diameter = _num(g, p, "diameter", None, gt=0)
    psd = _psd(g, p) if "psd" in g else None
    _one_of(g, p, "count", "volume_fraction")
    count = _int(g, p, "count", None, ge=1)
    vf = _num(g, p, "volume_fraction", None, gt=0, lt=1)
    r = _table(g, p, "region")
    rp = f"{p}.region"
    _keys(r, rp, ("shape", "min", "max"))
    _str(r, rp, "shape", "box", choices=("box",))
    lo, hi = _box(r, rp, dom)
    placement = _str(g, p, "placement", "lattice", choices=PLACEMENTS)
    seed = _int(g, p, "seed", 0, ge=0)
    return Group(material, shape, Region("box", min=lo, max=hi), placement, seed, diameter, psd,
                 count, vf, components)


def _particle(t, p, dom: Domain, names) -> Particle:
    _keys(t, p, ("position", "velocity", "angular_velocity", "diameter", "material"))
    pos = _vec3(t, p, "position")
    _point_inside(pos, f"{p}.position", dom)
    return Particle(pos, _num(t, p, "diameter", gt=0), _material_ref(t, p, names),
                    _vec3(t, p, "velocity", [0.0, 0.0, 0.0]), _vec3(t, p, "angular_velocity", [0.0, 0.0, 0.0]))


def _particles(root, dom: Domain) -> Particles | None:
    pt = _table(root, "", "particles", None)
    if pt is None:
        return None
    _keys(pt, "particles", ("material", "group", "particle", "relax_overlaps"))
    materials = _materials(pt)
    names = tuple(m.name for m in materials)
    groups = tuple(_group(g, f"particles.group[{i}]", dom, names)
                   for i, g in enumerate(_tables(pt, "particles", "group")))
    parts = tuple(_particle(t, f"particles.particle[{i}]", dom, names)
                  for i, t in enumerate(_tables(pt, "particles", "particle")))
    return Particles(materials, groups, parts, relax_overlaps=_bool(pt, "particles", "relax_overlaps", False))


def _output(root, dom: Domain, time: Time, has_fluid: bool, has_particles: bool) -> Output:
    o = _table(root, "", "output", {})
    _keys(o, "output", ("every", "fields", "particles", "checkpoint_every", "series_every", "region",
                        "stride", "precision", "compression", "compression_level", "report"))
    every = _num(o, "output", "every", time.end / 10, gt=0)
    default_fields = ["fill", "flag", "velocity", "density"] if has_fluid else ["flag"]
    fields = _choice_list(o, "output", "fields", default_fields, OUTPUT_FIELDS)
    if not has_fluid:
        for i, f in enumerate(fields):
            if f != "flag":
                _fail(f"output.fields[{i}]", f, 'a scene without [fluid] has only the "flag" field '
                      "(obstacles); particles are written with output.particles")
    particles = _bool(o, "output", "particles", has_particles)
    if not fields and not (particles and has_particles):
        _fail("output.fields", [], "is empty and there are no particles to write "
              "(output.particles = true with [particles]): snapshots would hold nothing")
    region = None
    r = _table(o, "output", "region", None)
    if r is not None:
        _keys(r, "output.region", ("shape", "min", "max"))
        _str(r, "output.region", "shape", "box", choices=("box",))
        lo, hi = _box(r, "output.region", dom)
        region = Region("box", min=lo, max=hi)
        shape = tuple(int(round(s / dom.dx)) for s in dom.size)
        clo, chi = _region_cells(region, dom.dx, shape)
        for a in range(3):
            if chi[a] <= clo[a]:
                _fail(f"output.region.max[{a}]", hi[a], f"the box [{lo[a]:g}, {hi[a]:g}] m along {AXES[a]} "
                      f"holds no cell centre (dx = {dom.dx:g} m): make it at least one cell wide")
    compression = _str(o, "output", "compression", "none", choices=COMPRESSIONS)
    level = _int(o, "output", "compression_level", None, ge=1)
    if level is not None:
        if level > 9:
            _fail("output.compression_level", level, "must be <= 9 (gzip levels 1..9)")
        if compression == "none":
            _fail("output.compression_level", level, 'needs output.compression = "gzip"')
    return Output(every=every, fields=fields, particles=particles,
                  checkpoint_every=_num(o, "output", "checkpoint_every", None, gt=0),
                  series_every=_num(o, "output", "series_every", None, gt=0), region=region,
                  stride=_int(o, "output", "stride", 1, ge=1),
                  precision=_str(o, "output", "precision", "float64", choices=PRECISIONS),
                  compression=compression, compression_level=4 if level is None else level,
                  report=_bool(o, "output", "report", False))


def _parallel(root) -> Parallel:
    t = _table(root, "", "parallel", {})
    _keys(t, "parallel", ("grid", "balance"))
    grid = _take(t, "parallel", "grid", "auto")
    if grid != "auto":
        if not (isinstance(grid, list) and len(grid) == 3 and all(
                isinstance(x, int) and not isinstance(x, bool) and x >= 1 for x in grid)):
            _fail("parallel.grid", grid, 'must be "auto" or a list of 3 positive integers')
        grid = tuple(grid)
    balance = None
    b = _table(t, "parallel", "balance", None)
    if b is not None:
        _keys(b, "parallel.balance", ("every", "threshold", "capacity"))
        balance = Balance(_int(b, "parallel.balance", "every", 200, ge=1),
                          _num(b, "parallel.balance", "threshold", 1.15, gt=1),
                          _num(b, "parallel.balance", "capacity", 2.0, ge=1))
    return Parallel(grid, balance)


def _numerics(root) -> Numerics:
    t = _table(root, "", "numerics", {})
    _keys(t, "numerics", ("precision",))
    return Numerics(_str(t, "numerics", "precision", "float64", choices=PRECISIONS))


TOP_KEYS = ("name", "description", "domain", "time", "fluid", "boundary", "obstacle", "particles",
            "output", "parallel", "numerics")


def _validate(root: dict, default_name: str) -> Scene:
    _keys(root, "", TOP_KEYS)
    name = _str(root, "", "name", default_name)
    if not name.strip() or "/" in name or "\\" in name:
        _fail("name", name, "must be a non-empty name without path separators")
    description = _str(root, "", "description", None)
    dom = _domain(root)
    time = _time(root)
    fluid = _fluid(root, dom)
    obstacles = _obstacles(root, dom)
    particles = _particles(root, dom)
    names = tuple(m.name for m in particles.materials) if particles else ()
    boundary, wall_material = _boundary(root, dom, names)
    has_particles = particles is not None and bool(particles.groups or particles.particles)
    output = _output(root, dom, time, fluid is not None, has_particles)
    scene = Scene(name=name, domain=dom, time=time, fluid=fluid, boundary=boundary,
                  wall_material=wall_material, obstacles=obstacles, particles=particles, output=output,
                  parallel=_parallel(root), numerics=_numerics(root), description=description, raw=root)
    return scene


# ----------------------------------------------------------------------------- particle placement

# Overlap allowed when a scene is read, as a fraction of the smaller (component) radius: a
# deeper overlap between two particles, or of a particle with a wall or an obstacle, is
# refused (or relaxed apart with particles.relax_overlaps = true). Placed lattices and
# random packings touch at most (overlap 0); the contact law would shoot deeper overlaps apart.
OVERLAP_TOLERANCE = 1e-3
RELAX_ITERATIONS = 500
_SHOWN = 3  # overlaps named in a refusal


def _components(allp, shapes):
    """World positions (K, 3), radii (K,) and owning particle index (K,) of every component sphere."""
    import numpy as np

    st = allp["shape"]
    cnt = shapes.count[st]
    owner = np.repeat(np.arange(len(st)), cnt)
    k = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    comp = shapes.first[st][owner] + k
    R = allp["radius"][owner]
    off = shapes.off[comp] * R[:, None]
    q = allp["q"][owner]
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    M = np.empty((len(owner), 3, 3))
    M[:, 0, 0], M[:, 0, 1], M[:, 0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    M[:, 1, 0], M[:, 1, 1], M[:, 1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    M[:, 2, 0], M[:, 2, 1], M[:, 2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    cx = allp["x"][owner] + np.einsum("kij,kj->ki", M, off)
    return cx, shapes.rad[comp] * R, owner


def _pairs(cx, cr, owner):
    """Component pairs (a, b) of different particles whose spheres overlap (a < b), by a cell hash."""
    import numpy as np

    n = len(cr)
    if n < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    h = 2.0 * float(cr.max())
    cell = np.floor((cx - cx.min(axis=0)) / h).astype(np.int64)
    dims = cell.max(axis=0) + 3
    key = ((cell[:, 0] + 1) * dims[1] + cell[:, 1] + 1) * dims[2] + cell[:, 2] + 1
    order = np.argsort(key, kind="stable")
    skey = key[order]
    A, B = [], []
    for ox in (-1, 0, 1):
        for oy in (-1, 0, 1):
            for oz in (-1, 0, 1):
                nk = key + (ox * dims[1] + oy) * dims[2] + oz
                lo = np.searchsorted(skey, nk, "left")
                hi = np.searchsorted(skey, nk, "right")
                cnt = hi - lo
                if not cnt.any():
                    continue
                a = np.repeat(np.arange(n), cnt)
                b = order[np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt) + np.repeat(lo, cnt)]
                keep = a < b
                A.append(a[keep])
                B.append(b[keep])
    a, b = np.concatenate(A), np.concatenate(B)
    keep = owner[a] != owner[b]
    a, b = a[keep], b[keep]
    d2 = ((cx[a] - cx[b]) ** 2).sum(axis=1)
    near = d2 < (cr[a] + cr[b]) ** 2
    return a[near], b[near]


def _obstacle_distance(region, P):
    """Signed distance (m; > 0 outside) of points P (K, 3) to a box/sphere/cylinder obstacle,
    and the unit normal pointing out of the obstacle at the nearest surface point."""
    import numpy as np

    if region.shape == "sphere":
        v = P - np.asarray(region.center)
        d = np.linalg.norm(v, axis=1)
        n = np.where(d[:, None] > 0, v / np.maximum(d, 1e-300)[:, None], [1.0, 0.0, 0.0])
        return d - region.radius, n
    if region.shape == "box":
        lo, hi = np.asarray(region.min), np.asarray(region.max)
        c = np.clip(P, lo, hi)
        v = P - c
        d = np.linalg.norm(v, axis=1)
        n = v / np.maximum(d, 1e-300)[:, None]
        inside = d == 0
        if inside.any():  # depth to the nearest face
            Q = P[inside]
            depths = np.concatenate([Q - lo, hi - Q], axis=1)
            f = depths.argmin(axis=1)
            n_in = np.zeros((len(Q), 3))
            n_in[np.arange(len(Q)), f % 3] = np.where(f < 3, -1.0, 1.0)
            d[inside] = -depths[np.arange(len(Q)), f]
            n[inside] = n_in
        return d, n
    if region.shape == "cylinder":
        ax = "xyz".index(region.axis)
        base = np.asarray(region.base)
        t = P[:, ax] - base[ax]
        r = P - base
        r[:, ax] = 0.0
        rho = np.linalg.norm(r, axis=1)
        u = np.where(rho[:, None] > 0, r / np.maximum(rho, 1e-300)[:, None], np.eye(3)[(ax + 1) % 3])
        e = np.eye(3)[ax]
        dr, dt = rho - region.radius, np.maximum(-t, t - region.height)
        inside = (dr < 0) & (dt < 0)
        out_d = np.sqrt(np.maximum(dr, 0) ** 2 + np.maximum(dt, 0) ** 2)
        nr, nt = np.maximum(dr, 0)[:, None] * u, (np.maximum(dt, 0) * np.where(t < 0, -1.0, 1.0))[:, None] * e
        n = (nr + nt) / np.maximum(out_d, 1e-300)[:, None]
        side = dr > dt  # inside: the nearer surface
        n_in = np.where(side[:, None], u, np.where(t[:, None] < region.height / 2, -e, e))
        d = np.where(inside, np.maximum(dr, dt), out_d)
        n = np.where(inside[:, None], n_in, n)
        return d, n
    return None, None  # cones are not solid to particles (the DEM refuses them itself)


def _overlaps(scene, cx, cr, owner):
    """Every overlap deeper than the tolerance: list of (depth, kind, a, b, normal) with kind
    "pair" (components a, b; normal from a to b), "wall" (component a, wall b) or
    "obstacle" (component a, obstacle b); normal: the direction to push component a."""
    import numpy as np

    from parlbm.contacts import walls

    out = []
    # periodic axes: images (shifted by +L) of the components near the low face, so that a
    # pair across the boundary is seen once (as component, image)
    px, src = cx, np.arange(len(cr))
    reach = 2.0 * float(cr.max()) if len(cr) else 0.0
    for ax in range(3):
        if scene.domain.periodic[ax]:
            near = px[:, ax] < reach
            img = px[near].copy()
            img[:, ax] += scene.domain.size[ax]
            px, src = np.vstack([px, img]), np.concatenate([src, src[near]])
    a, b = _pairs(px, cr[src], owner[src])
    keep = (a < len(cr)) | (b < len(cr))  # not two images of one pair seen inside the domain
    a, b = a[keep], b[keep]
    if len(a):
        v = px[b] - px[a]
        a, b = src[a], src[b]
        d = np.linalg.norm(v, axis=1)
        depth = cr[a] + cr[b] - d
        bad = depth > OVERLAP_TOLERANCE * np.minimum(cr[a], cr[b])
        for i in np.nonzero(bad)[0]:
            n = v[i] / d[i] if d[i] > 0 else None
            out.append((float(depth[i]), "pair", int(a[i]), int(b[i]), n))
    pts, nrm, _ = walls(scene, scene.domain.size)
    for w in range(len(pts)):
        s_ = (cx - pts[w]) @ nrm[w]
        depth = cr - s_
        for i in np.nonzero(depth > OVERLAP_TOLERANCE * cr)[0]:
            out.append((float(depth[i]), "wall", int(i), w, nrm[w]))
    for o, obst in enumerate(scene.obstacles):
        d, n = _obstacle_distance(obst.region, cx)
        if d is None:
            continue
        depth = cr - d
        for i in np.nonzero(depth > OVERLAP_TOLERANCE * cr)[0]:
            out.append((float(depth[i]), "obstacle", int(i), o, n[i]))
    return out


def _source(scene, pid):
    """Which scene entry particle `pid` comes from (ids: groups in order, then explicit particles)."""
    from parlbm.particles import _counts

    P = scene.particles
    start = 0
    for g, grp in enumerate(P.groups):
        dia = grp.psd.diameters if grp.psd else (grp.diameter,)
        frac = grp.psd.mass_fractions if grp.psd else (1.0,)
        n = int(_counts(grp, dia, frac).sum())
        if pid < start + n:
            return f"particles.group[{g}]"
        start += n
    return f"particles.particle[{pid - start}]"


def _describe_overlap(scene, ov, allp, owner):
    depth, kind, a, b, _ = ov
    pa = int(owner[a])

    def where(p):
        x = allp["x"][p]
        return f"id {int(allp['id'][p])} ({_source(scene, p)}) at ({x[0]:.6g}, {x[1]:.6g}, {x[2]:.6g}) m"

    if kind == "pair":
        pb = int(owner[b])
        same = bool((allp["x"][pa] == allp["x"][pb]).all())
        return (f"{where(pa)} and {where(pb)} " + ("coincide" if same else f"overlap by {depth:.3g} m"))
    faces = [f for f in FACES if not scene.domain.periodic[FACES.index(f) // 2]
             and scene.boundary[f].type in ("no_slip", "free_slip", "velocity")]
    what = f"the wall {faces[b]}" if kind == "wall" else f'the obstacle "{scene.obstacles[b].name}"'
    return f"{where(pa)} cuts {depth:.3g} m into {what}"


def check_placement(scene):
    """Validate the initial particle placement of a scene: coincident or overlapping particles
    (deeper than OVERLAP_TOLERANCE of the smaller radius) and particles cutting into walls or
    obstacles raise SceneError with their ids and positions; with particles.relax_overlaps the
    movable particles (explicit ones, and group spheres when every group is of spheres) are
    pushed apart first and the scene returned with them as explicit particles. Not collective;
    deterministic (every rank gets the same answer)."""
    import dataclasses

    import numpy as np

    from parlbm.particles import ShapeTable, generate

    P = scene.particles
    shapes = ShapeTable()
    try:
        allp = generate(scene, shapes)
    except ValueError as exc:
        raise SceneError("particles", None, "", raw=f"scene error: particles: {exc}") from None
    cx, cr, owner = _components(allp, shapes)
    found = _overlaps(scene, cx, cr, owner)
    if not found:
        return scene
    tol = f"tolerance {OVERLAP_TOLERANCE:g} of the smaller radius"
    if not P.relax_overlaps:
        found.sort(key=lambda o: -o[0])
        shown = "; ".join(_describe_overlap(scene, o, allp, owner) for o in found[:_SHOWN])
        more = f" (and {len(found) - _SHOWN} more)" if len(found) > _SHOWN else ""
        raise SceneError("particles", None, "", raw=(
            f"scene error: particles: {len(found)} overlap(s) in the initial placement ({tol}): {shown}{more}; "
            "move them apart, or set particles.relax_overlaps = true to push them apart before the run"))
    all_spheres = all(g.shape == "sphere" for g in P.groups)
    n_groups = len(allp["id"]) - len(P.particles)
    movable = np.ones(len(allp["id"]), bool) if all_spheres else np.arange(len(allp["id"])) >= n_groups
    x0 = allp["x"].copy()
    lo, hi = np.zeros(3), np.asarray(scene.domain.size, float)
    for it in range(RELAX_ITERATIONS):
        move = np.zeros_like(allp["x"])
        stuck = None
        for depth, kind, a, b, n in found:
            pa = owner[a]
            step = depth * (1.0 + 1e-3) + 1e-12 * cr[a]
            if kind == "pair":
                pb = owner[b]
                if n is None:  # coincident: a fixed direction per pair (deterministic)
                    ang = 2.399963229728653 * (pa + 1) * (pb + 1)
                    n = np.array([math.cos(ang), math.sin(ang), 0.3])
                    n /= np.linalg.norm(n)
                share = 0.5 if movable[pa] and movable[pb] else 1.0
                for p, sgn in ((pa, -1.0), (pb, 1.0)):
                    if movable[p]:
                        move[p] += sgn * share * step * n
                if not (movable[pa] or movable[pb]):
                    stuck = (depth, kind, a, b, n)
            elif movable[pa]:
                move[pa] += step * n
            else:
                stuck = (depth, kind, a, b, n)
        if stuck is not None:
            raise SceneError("particles.relax_overlaps", True, "", raw=(
                "scene error: particles.relax_overlaps = true: cannot move "
                + _describe_overlap(scene, stuck, allp, owner)
                + " (only spheres are moved, and group particles only when every group is of spheres)"))
        x = allp["x"] + move
        for ax in range(3):  # periodic axes wrap, the others stay inside the box
            x[:, ax] = np.mod(x[:, ax], hi[ax]) if scene.domain.periodic[ax] else np.clip(x[:, ax], lo[ax], hi[ax])
        allp["x"] = x
        cx, cr, owner = _components(allp, shapes)
        found = _overlaps(scene, cx, cr, owner)
        if not found:
            break
    else:
        found.sort(key=lambda o: -o[0])
        raise SceneError("particles.relax_overlaps", True, "", raw=(
            f"scene error: particles.relax_overlaps = true: {len(found)} overlap(s) remain after "
            f"{RELAX_ITERATIONS} relaxation sweeps ({tol}), e.g. {_describe_overlap(scene, found[0], allp, owner)}: "
            "the particles do not fit; use fewer or smaller ones or a larger region"))
    moved = np.linalg.norm(allp["x"] - x0, axis=1)
    names = [m.name for m in P.materials]
    parts = list(P.particles)
    groups = P.groups
    first = 0
    if all_spheres and moved[:n_groups].any():  # group spheres moved: all become explicit (same ids)
        groups, first = (), 0
        parts = [None] * len(allp["id"])
    else:
        first = n_groups
    for p in range(first, len(allp["id"])):
        k = p - first
        old = P.particles[p - n_groups] if p >= n_groups else None
        parts[k] = Particle(tuple(float(v) for v in allp["x"][p]), 2.0 * float(allp["radius"][p]),
                            names[int(allp["mat"][p])],
                            old.velocity if old else (0.0, 0.0, 0.0), old.angular_velocity if old else (0.0, 0.0, 0.0))
    note = (f"particles.relax_overlaps: {int((moved > 0).sum())} particle(s) moved apart before the run "
            f"(largest move {moved.max():.3g} m, {it + 1} sweep(s))")
    return dataclasses.replace(scene, particles=dataclasses.replace(P, groups=tuple(groups), particles=tuple(parts),
                                                                  relaxed=note))


# ----------------------------------------------------------------------------- overrides

_SEGMENT = re.compile(r"([A-Za-z_][A-Za-z0-9_-]*)((?:\[\d+\])*)")
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def parse_override(item: str) -> tuple[list, object]:
    """'a.b[0].c=VALUE' -> (['a', 'b', 0, 'c'], parsed TOML value).

    The value is parsed as TOML; a value that is not TOML but a plain identifier
    (e.g. bingham) is taken as a string."""
    if "=" not in item:
        raise SceneError(item, None, "", raw=f"scene error: --set {item}: expected KEY=VALUE")
    key, text = item.split("=", 1)
    key, text = key.strip(), text.strip()
    path = []
    for seg in key.split("."):
        m = _SEGMENT.fullmatch(seg)
        if not m:
            raise SceneError(key, None, "", raw=f"scene error: --set {item}: invalid key path {key!r}")
        path.append(m.group(1))
        path.extend(int(i) for i in re.findall(r"\[(\d+)\]", m.group(2)))
    try:
        value = tomllib.loads("v = " + text)["v"]
    except tomllib.TOMLDecodeError:
        if not _IDENT.fullmatch(text):
            raise SceneError(key, text, "", raw=f"scene error: --set {item}: value is not valid TOML") from None
        value = text
    return path, value


def apply_overrides(d: dict, overrides) -> dict:
    """Apply --set items to the raw dict d in place (creating intermediate tables); returns d.

    Nothing is checked here beyond the path itself: the result is validated as a whole."""
    for item in overrides:
        path, value = parse_override(item)
        node, where = d, ""
        for n, k in enumerate(path):
            if isinstance(k, int):
                ok = isinstance(node, list) and k < len(node)
                why = "does not exist" if isinstance(node, list) else "is not a list"
            else:
                ok = isinstance(node, dict)
                why = "is not a table"
            if not ok:
                bad = where if why != "does not exist" else _join(where, k)
                raise SceneError(bad, None, "", raw=f"scene error: --set {item}: {bad} {why}")
            if n == len(path) - 1:
                node[k] = value
            else:
                if isinstance(k, str) and k not in node:
                    node[k] = [] if isinstance(path[n + 1], int) else {}
                node, where = node[k], _join(where, k)
    return d


# ----------------------------------------------------------------------------- entry points


def scene_from_dict(d: dict, overrides=(), *, name: str = "scene") -> Scene:
    """Validate a raw scene dict (after applying overrides) into a Scene. d is not modified.

    name: the scene name when d has none (load_scene passes the file stem)."""
    raw = apply_overrides(copy.deepcopy(d), overrides)
    return _validate(raw, name)


def load_scene(path, overrides=()) -> Scene:
    """Read a TOML scene file, apply `--set KEY=VALUE` overrides and validate it, with its
    initial particle placement (check_placement: overlaps refused or relaxed apart)."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            d = tomllib.load(fh)
    except OSError as exc:
        raise SceneError(str(p), None, "", raw=f"scene error: cannot read {p}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(str(p), None, "", raw=f"scene error: {p}: invalid TOML: {exc}") from None
    scene = scene_from_dict(d, overrides, name=p.stem)
    if scene.has_particles:  # the initial placement of a scene file (scene_from_dict leaves it to the caller)
        scene = check_placement(scene)
    return scene
