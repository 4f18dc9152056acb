"""The scene reference (docs/scenes.md), generated from the scene validator so it cannot drift.

parlbm.scene has no declarative schema: its keys, types, defaults and bounds live in the calls
of its typed getters (`_num(d, "fluid", "tau_min", 0.505, gt=0.5)`, `_keys(d, path, allowed)`,
...). This module runs `scene_from_dict` on a few sample scenes that take every branch, with
those getters wrapped so that each call is recorded: the key path, its type, its default (or
that it is required) and its bounds or choices. `_keys` gives the allowed keys of every table,
which is the authoritative list: a key allowed there but never read by the samples, a key
without an entry in META (unit and meaning, the one part written by hand), or an entry of
META for a key that no longer exists makes `generate()` raise. tests/test_docs.py checks that
docs/scenes.md is exactly what `generate()` returns.

    python -m parlbm.scene_docs            # rewrite docs/scenes.md
    python -m parlbm.scene_docs --check    # exit 1 if docs/scenes.md is out of date

Not collective; reads no files but docs/scenes.md (with --check).
"""
from __future__ import annotations

import copy
import re
import sys
from pathlib import Path

from parlbm import scene as S

DOC = Path(__file__).resolve().parent.parent / "docs" / "scenes.md"

# ----------------------------------------------------------------------------- sample scenes
# Together they take every branch of the validator: every rheology, fill, obstacle and particle
# shape, both face forms, every optional table. They are validated, never run.

_DOMAIN = {"size": [0.1, 0.05, 0.1], "dx": 0.01, "periodic": [False, True, False], "gravity": [0.0, 0.0, -9.81]}

SAMPLES = [
    {   # free surface, Newtonian with LES, every fill and obstacle shape, open faces, all output options
        "name": "all_fluid", "description": "sample",
        "domain": _DOMAIN,
        "time": {"end": 1.0, "dt": 1e-4, "characteristic_velocity": 1.0},
        "fluid": {"density": 1000.0, "rheology": "newtonian", "viscosity": 1e-3, "collision": "bgk",
                  "les": {"model": "smagorinsky", "cs": 0.1}, "tau_min": 0.51, "tau_max": 4.0, "trt_magic": 0.25,
                  "fill": [{"shape": "box", "min": [0, 0, 0], "max": [0.05, 0.05, 0.05]},
                           {"shape": "cylinder", "base": [0.05, 0.02, 0.0], "radius": 0.01, "height": 0.02},
                           {"shape": "cone", "base": [0.05, 0.02, 0.0], "radius": 0.01, "height": 0.02},
                           {"shape": "sphere", "center": [0.05, 0.02, 0.05], "radius": 0.01}]},
        "boundary": {"x_min": {"type": "velocity", "value": [0.1, 0.0, 0.0]},
                     "x_max": {"type": "pressure", "value": 0.0}, "z_min": {"type": "no_slip"},
                     "z_max": "outflow"},
        "obstacle": [{"name": "b", "shape": "box", "min": [0.06, 0, 0], "max": [0.07, 0.05, 0.02]},
                     {"name": "c", "shape": "cylinder", "base": [0.08, 0.0, 0.02], "axis": "y", "radius": 0.005,
                      "height": 0.05},
                     {"name": "s", "shape": "sphere", "center": [0.08, 0.02, 0.08], "radius": 0.005}],
        "output": {"every": 0.1, "fields": ["fill", "velocity"], "particles": False, "checkpoint_every": 0.5,
                   "series_every": 0.01, "region": {"shape": "box", "min": [0, 0, 0], "max": [0.05, 0.05, 0.05]},
                   "stride": 2, "precision": "float32", "compression": "gzip", "compression_level": 5, "report": False},
        "parallel": {"grid": [1, 1, 1], "balance": {"every": 100, "threshold": 1.2}},
        "numerics": {"precision": "float32"},
    },
    {   # defaults everywhere, Bingham
        "domain": {"size": [0.1, 0.05, 0.1], "dx": 0.01}, "time": {"end": 2.0},
        "fluid": {"density": 1000.0, "rheology": "bingham", "plastic_viscosity": 0.1, "yield_stress": 5.0},
        "parallel": {"balance": {}}, "numerics": {},
    },
    {"domain": {"size": [0.1, 0.05, 0.1], "dx": 0.01}, "time": {"end": 1.0},
     "fluid": {"density": 1000.0, "rheology": "herschel_bulkley", "consistency": 0.1, "flow_index": 0.5,
               "yield_stress": 5.0, "les": {}}},
    {"domain": {"size": [0.1, 0.05, 0.1], "dx": 0.01}, "time": {"end": 1.0},
     "fluid": {"density": 1000.0, "rheology": "power_law", "consistency": 0.1, "flow_index": 0.5}},
    {   # dry granular: every particle shape and option
        "domain": _DOMAIN, "time": {"end": 1.0},
        "boundary": {"material": "sand"},
        "particles": {
            "relax_overlaps": True,
            "material": [{"name": "sand", "density": 2650.0, "young_modulus": 1e7, "poisson_ratio": 0.3,
                          "restitution": 0.5, "friction": 0.5}, {"name": "soft", "density": 2000.0,
                                                                 "young_modulus": 1e6}],
            "group": [{"material": "sand", "shape": "sphere", "diameter": 0.01, "count": 2, "placement": "lattice",
                       "region": {"shape": "box", "min": [0, 0, 0], "max": [0.05, 0.05, 0.05]}},
                      {"material": "soft", "shape": "tetrahedron", "psd": {"diameters": [0.01, 0.012],
                                                                           "mass_fractions": [0.5, 0.5]},
                       "volume_fraction": 0.1, "placement": "random", "seed": 3,
                       "region": {"min": [0, 0, 0.05], "max": [0.1, 0.05, 0.1]}},
                      {"material": "sand", "shape": "clump", "components": [[0, 0, 0, 0.005], [0.004, 0, 0, 0.005]],
                       "diameter": 0.01, "count": 1, "region": {"min": [0.06, 0, 0], "max": [0.1, 0.05, 0.05]}}],
            "particle": [{"position": [0.09, 0.02, 0.09], "velocity": [0, 0, -1], "angular_velocity": [0, 0, 0],
                          "diameter": 0.005, "material": "sand"}, {"position": [0.09, 0.04, 0.09],
                                                                   "diameter": 0.005, "material": "sand"}],
        },
        "output": {"fields": [], "particles": True},
    },
    {"domain": {"size": [0.1, 0.05, 0.1], "dx": 0.01}, "time": {"end": 1.0},
     "particles": {"material": [{"name": "m", "density": 2650.0, "young_modulus": 1e7}],
                   "group": [{"material": "m", "diameter": 0.01, "count": 1,
                              "region": {"min": [0, 0, 0], "max": [0.1, 0.05, 0.1]}}]}},
]

# ----------------------------------------------------------------------------- what the code cannot say
# Per key path ([] for any index, <face> for x_min ... z_max): unit and meaning; optionally
# type (for keys read without a typed getter), default (where it is computed) and rule
# (checks the validator makes by hand, outside the getters' bounds).
# Region keys are shared by fluid.fill[], obstacle[], particles.group[].region, output.region.
REGION_META = {
    "shape": ("", "geometric shape of the region"),
    "min": ("m", "low corner of the box", {"rule": "inside the domain"}),
    "max": ("m", "high corner of the box", {"rule": "inside the domain; > min on every axis"}),
    "center": ("m", "centre of the sphere", {"rule": "inside the domain (the sphere may reach out of it: clipped)"}),
    "base": ("m", "centre of the base disc", {"rule": "inside the domain"}),
    "radius": ("m", "radius"),
    "height": ("m", "height along the axis (fill regions: opposite to gravity, +z without gravity)"),
    "axis": ("", "axis of the cylinder"),
}
REGION_TABLES = ("fluid.fill[]", "obstacle[]", "particles.group[].region", "output.region")

META = {
    "name": ("", "scene name (run.json, default output folder runs/<name>)",
             {"default": "the file name without .toml", "rule": "non-empty, no path separators"}),
    "description": ("", "free text"),
    "domain": ("", "the box [0, size] and its lattice"),
    "time": ("", "simulated time and time step"),
    "fluid": ("", "liquid phase; absent: a dry granular (DEM-only) run"),
    "boundary": ("", "the six domain faces"),
    "obstacle": ("", "named static solids; the force on each goes to series.csv"),
    "particles": ("", "DEM phase; absent: no particles"),
    "output": ("", "snapshots, series and checkpoints"),
    "parallel": ("", "process grid and load balancing"),
    "numerics": ("", "storage precision"),
    "domain.size": ("m", "edge lengths of the box from the origin",
                    {"rule": "each a whole number of cells of dx (within 1e-6)"}),
    "domain.dx": ("m", "lattice spacing", {"rule": "<= the smallest domain size"}),
    "domain.periodic": ("", "periodic axes", {"type": "[bool, bool, bool]"}),
    "domain.gravity": ("m/s^2", "body acceleration; tilt it for an inclined channel"),
    "time.end": ("s", "simulated time to run"),
    "time.dt": ("s", "time step; absent: chosen so that characteristic_velocity is lattice velocity 0.1"),
    "time.characteristic_velocity": ("m/s", "the largest expected speed",
                                     {"default": "sqrt(2 g H) of the domain height"}),
    "fluid.density": ("kg/m^3", "liquid density"),
    "fluid.rheology": ("", "constitutive law; each takes the parameters listed under fluid.<parameter>"),
    "fluid.viscosity": ("Pa s", "dynamic viscosity"),
    "fluid.plastic_viscosity": ("Pa s", "Bingham plastic viscosity"),
    "fluid.yield_stress": ("Pa", "yield stress"),
    "fluid.consistency": ("Pa s^n", "consistency K"),
    "fluid.flow_index": ("", "flow index n"),
    "fluid.collision": ("", "collision operator"),
    "fluid.les": ("", "large-eddy model; absent: none"),
    "fluid.les.model": ("", "LES model"),
    "fluid.les.cs": ("", "Smagorinsky constant"),
    "fluid.tau_min": ("lattice", "lower clip of the local relaxation time (non-Newtonian, LES)"),
    "fluid.tau_max": ("lattice", "upper clip of the local relaxation time; the unyielded plug is a fluid of "
                      "viscosity (tau_max - 1/2)/3", {"default": "max(5, tau_min + 1)", "rule": "must be > tau_min"}),
    "fluid.trt_magic": ("", "TRT magic parameter Lambda (3/16: bounce-back walls exactly half-way)"),
    "fluid.fill": ("", "initial liquid bodies; any gas left makes the run free-surface; absent: all liquid"),
    "boundary.<face>": ("", "face x_min, x_max, y_min, y_max, z_min or z_max: a type, or a table "
                        "{ type, value }", {"type": "string or table",
                                            "default": '"no_slip"; "periodic" on a periodic axis',
                                            "rule": 'must be "periodic" exactly on periodic axes; velocity '
                                                    'and pressure need the table form with a value'}),
    "boundary.<face>.type": ("", "face type"),
    "boundary.<face>.value": ("m/s or Pa", "velocity [u, v, w] (m/s; a moving wall, or an inflow with a normal "
                              "component) or pressure (Pa, relative to the reference)",
                              {"type": "[x, y, z] or number", "default": "required for velocity, pressure",
                               "rule": 'only for type "velocity" or "pressure"'}),
    "boundary.material": ("", "DEM material of the walls",
                          {"default": "the first particles.material", "rule": "must name a particles.material"}),
    "obstacle[].name": ("", "name of the obstacle (series.csv columns obstacle.<name>.force_x/_y/_z)",
                        {"rule": "unique"}),
    "particles.material": ("", "DEM materials", {"default": "required (at least one)"}),
    "particles.group": ("", "particles placed in a box region"),
    "particles.particle": ("", "explicit spherical particles"),
    "particles.relax_overlaps": ("", "push overlapping initial particles apart before the run (spheres) "
                                 "instead of refusing the scene"),
    "particles.material[].name": ("", "material name", {"rule": "unique"}),
    "particles.material[].density": ("kg/m^3", "grain density"),
    "particles.material[].young_modulus": ("Pa", "Young's modulus (softened, as usual in DEM)"),
    "particles.material[].poisson_ratio": ("", "Poisson's ratio"),
    "particles.material[].restitution": ("", "normal restitution coefficient"),
    "particles.material[].friction": ("", "Coulomb friction coefficient"),
    "particles.group[].material": ("", "material of the group", {"rule": "must name a particles.material"}),
    "particles.group[].shape": ("", "particle shape (tetrahedron: a rigid clump of 4 spheres)"),
    "particles.group[].diameter": ("m", "volume-equivalent diameter"),
    "particles.group[].psd": ("", "particle size distribution"),
    "particles.group[].psd.diameters": ("m", "diameters of the classes", {"type": "list of numbers"}),
    "particles.group[].psd.mass_fractions": ("", "mass fraction of each class",
                                             {"type": "list of numbers",
                                              "rule": "one per diameter; sum to 1 (within 1e-9)"}),
    "particles.group[].count": ("", "number of particles"),
    "particles.group[].volume_fraction": ("", "solid volume fraction of the region",
),
    "particles.group[].region": ("", "box the particles are placed in"),
    "particles.group[].placement": ("", "placement in the region"),
    "particles.group[].seed": ("", "random seed (placement = \"random\")"),
    "particles.group[].components": ("m", "clump spheres [x, y, z, r] relative to the clump's reference point",
                                     {"type": "list of [x, y, z, r]", "default": 'required for shape "clump"',
                                      "rule": 'only for shape = "clump"'}),
    "particles.particle[].position": ("m", "centre", {"rule": "inside the domain"}),
    "particles.particle[].velocity": ("m/s", "initial velocity"),
    "particles.particle[].angular_velocity": ("rad/s", "initial angular velocity"),
    "particles.particle[].diameter": ("m", "diameter"),
    "particles.particle[].material": ("", "material", {"rule": "must name a particles.material"}),
    "output.every": ("s", "snapshot interval (simulated time)", {"default": "time.end / 10"}),
    "output.fields": ("", "snapshot fields",
                      {"default": '["fill", "flag", "velocity", "density"]; ["flag"] without [fluid]',
                       "rule": 'without [fluid] only "flag"; empty only with particles to write'}),
    "output.particles": ("", "write particles in snapshots", {"default": "true when the scene has particles"}),
    "output.checkpoint_every": ("s", "checkpoint interval (simulated time); checkpoints are also written at the "
                                "end and on SIGTERM, SIGUSR1 and SIGINT"),
    "output.series_every": ("s", "series.csv interval (simulated time)", {"default": "output.every"}),
    "output.region": ("", "write only the cells whose centres lie in this box",
                      {"rule": "at least one cell centre along each axis"}),
    "output.stride": ("", "every k-th cell of the region along each axis"),
    "output.precision": ("", "precision of the float fields in snapshots"),
    "output.compression": ("", "snapshot compression (chunked, shuffle + gzip)"),
    "output.compression_level": ("", "gzip level", {"default": "4", "rule": 'must be <= 9; needs compression = "gzip"'}),
    "output.report": ("", "write DIR/report/ (plots and summary.md, as `parlbm report DIR`) when the run ends",
                      {"default": "false"}),
    "parallel.grid": ("", 'process grid: "auto" (slabs along the longest axis; with parallel.balance along z when '
                          'z has 8 planes per rank or more) or [px, py, pz]',
                      {"type": 'string or [int, int, int]', "rule": '"auto" or 3 positive integers; '
                                                                   'their product must be the rank count'}),
    "parallel.balance": ("", "dynamic load balancing: slabs re-split to equal measured cost (2+ ranks)"),
    "parallel.balance.every": ("steps", "check interval"),
    "parallel.balance.threshold": ("", "re-split when max/mean cost exceeds it"),
    "parallel.balance.capacity": ("", "z planes a block may hold, as a multiple of the equal split's: the "
                                      "populations are allocated for them, so that moving the z cuts compiles nothing"),
    "numerics.precision": ("", "population storage precision"),
}

# ----------------------------------------------------------------------------- tracing

_PRIORITY = {"_take": 0, "_table": 2, "_tables": 2, "_num": 3, "_int": 3, "_str": 3, "_bool": 3, "_vec3": 3,
             "_choice_list": 3}
_TYPES = {"_num": "number", "_int": "integer", "_str": "string", "_bool": "boolean", "_vec3": "[x, y, z]",
          "_table": "table", "_tables": "array of tables", "_choice_list": "list of strings"}
_FACE = re.compile(r"\b[xyz]_(?:min|max)\b")


def _norm(path: str) -> str:
    """Key path with indices as [] and the face names as <face>."""
    return _FACE.sub("<face>", re.sub(r"\[\d+\]", "[]", path))


class _Trace:
    def __init__(self):
        self.tables: dict[str, dict[str, set]] = {}   # table path -> key -> shapes it is allowed for (None: any)
        self.reads: dict[str, dict] = {}             # key path -> kind, rules, defaults
        self.elements: dict[str, dict] = {}          # key path -> element suffix -> rules
        self.sample_defaults: dict[str, object] = {}  # key path -> first default seen in this sample
        self.one_of: dict[str, tuple] = {}            # key path -> the keys of which exactly one is given

    def table(self, path, allowed, what):
        m = re.search(r'for shape "(\w+)"', what or "")
        keys = self.tables.setdefault(_norm(path), {})
        for k in allowed:
            keys.setdefault(_norm(k), set()).add(m.group(1) if m else None)

    def read(self, getter, path, key, default, rule=None):
        p = _norm(S._join(path, key))
        r = self.reads.setdefault(p, {"getter": getter, "rules": [], "defaults": set(), "order": len(self.reads)})
        if _PRIORITY[getter] > _PRIORITY[r["getter"]]:
            r["getter"] = getter
        if rule and rule not in r["rules"]:
            r["rules"].append(rule)
        if p not in self.sample_defaults:
            self.sample_defaults[p] = default

    def element(self, path, rule):
        m = re.match(r"(.*?)((?:\[\d+\])+)$", path)
        if not m:
            return
        p = _norm(m.group(1))
        idx = re.findall(r"\[(\d+)\]", m.group(2))
        e = self.elements.setdefault(p, {"idx": [set() for _ in idx], "rules": []})
        for s, i in zip(e["idx"], idx):
            s.add(i)
        if rule not in e["rules"]:
            e["rules"].append(rule)

    def end_sample(self):
        for p, d in self.sample_defaults.items():
            self.reads[p]["defaults"].add(_show_default(d))
        self.sample_defaults = {}


def _show_default(d) -> str:
    if d is S._REQUIRED:
        return "required"
    if d is None:
        return "absent"
    return S._show(d)


def trace(samples=SAMPLES) -> _Trace:
    """Validate the samples with the scene getters wrapped; returns what they read."""
    t = _Trace()
    orig = {n: getattr(S, n) for n in ("_keys", "_take", "_num", "_int", "_str", "_bool", "_vec3", "_table",
                                       "_tables", "_choice_list", "_check_num", "_one_of")}

    def rec(name, rule_of=lambda kw: None):
        def w(d, path, key, default=S._REQUIRED, *a, **kw):
            if name == "_choice_list":  # (d, path, key, default, choices)
                kw = {"choices": a[0] if a else kw.get("choices")}
            t.read(name, path, key, default, rule_of(kw))
            return orig[name](d, path, key, default, *a, **kw) if name != "_choice_list" else \
                orig[name](d, path, key, default, kw["choices"])
        return w

    def bounds(kw):
        b = {k: kw.get(k) for k in ("gt", "ge", "lt", "le")}
        return S._bounds_rule(**b) if any(v is not None for v in b.values()) else None

    def choices(kw):
        c = kw.get("choices")
        return f"one of: {', '.join(c)}" if c else None

    def each_choice(kw):
        return f"each one of: {', '.join(kw['choices'])}"

    def keys(d, path, allowed, what=""):
        t.table(path, allowed, what)
        return orig["_keys"](d, path, allowed, what)

    def tables(d, path, key):
        t.read("_tables", path, key, None)
        return orig["_tables"](d, path, key)

    def take(d, path, key, default):
        t.read("_take", path, key, default)
        return orig["_take"](d, path, key, default)

    def check_num(v, p, gt=None, ge=None, lt=None, le=None):
        if any(b is not None for b in (gt, ge, lt, le)):
            t.element(p, S._bounds_rule(gt, ge, lt, le))
        return orig["_check_num"](v, p, gt=gt, ge=ge, lt=lt, le=le)

    def one_of(d, p, a, b):
        for k in (a, b):
            t.one_of[_norm(S._join(p, k))] = (a, b)
        return orig["_one_of"](d, p, a, b)

    wrapped = {"_one_of": one_of, "_keys": keys, "_take": take, "_tables": tables, "_check_num": check_num,
               "_num": rec("_num", bounds), "_int": rec("_int", bounds), "_str": rec("_str", choices),
               "_bool": rec("_bool"), "_vec3": rec("_vec3"), "_table": rec("_table"),
               "_choice_list": rec("_choice_list", each_choice)}
    try:
        for n, f in wrapped.items():
            setattr(S, n, f)
        for s in samples:
            S.scene_from_dict(copy.deepcopy(s))
            t.end_sample()
    finally:
        for n, f in orig.items():
            setattr(S, n, f)
    return t


# ----------------------------------------------------------------------------- rendering


def _meta(path: str):
    table, _, key = path.rpartition(".")
    m = META.get(path)
    if m is None and table in REGION_TABLES:
        m = REGION_META.get(key)
    if m is None:
        return None
    unit, text, extra = (m + ({},))[:3]
    return unit, text, extra


def _cell(s: str) -> str:
    return s.replace("|", "\\|")


def generate() -> str:
    """The Markdown text of docs/scenes.md. Raises RuntimeError when the schema and META disagree."""
    t = trace()
    problems = []
    rows_of: dict[str, list] = {}
    used_meta = set()
    for table, keys in t.tables.items():
        for key, shapes in keys.items():
            path = S._join(table, key) if table else key
            r = t.reads.get(path)
            sub = path in t.tables or path + "[]" in t.tables
            if r is None:
                problems.append(f"{path}: allowed by the validator but not read by any sample scene (add one)")
                continue
            m = _meta(path)
            if m is None:
                problems.append(f"{path}: no unit/meaning in parlbm.scene_docs.META")
                continue
            used_meta.add(path if path in META else ("region", key))
            unit, text, extra = m
            kind = extra.get("type") or _TYPES.get(r["getter"])
            if kind is None:
                problems.append(f"{path}: read without a typed getter; give META a 'type'")
                continue
            defaults = sorted(r["defaults"])
            if "default" in extra:
                default = extra["default"]
            elif path in t.one_of:
                default = "exactly one of " + ", ".join(t.one_of[path])
            elif len(defaults) == 1:
                default = defaults[0]
            else:
                problems.append(f"{path}: default differs between samples ({', '.join(defaults)}); give META one")
                continue
            rules = list(r["rules"])
            e = t.elements.get(path)
            if e:
                label = "".join(f"[{next(iter(s))}]" if len(s) == 1 and i > 0 else "[i]"
                                for i, s in enumerate(e["idx"]))
                rules.append(f"each {label} " + "; ".join(e["rules"]))
            if key in S.RHEOLOGY_KEYS and table == "fluid":
                needs = [n for n, ks in S.RHEOLOGIES.items() if key in ks]
                rules.append("for rheology " + ", ".join(needs) + " (required there, refused otherwise)")
                default = "required (see rule)"
            if extra.get("rule"):
                rules.append(extra["rule"])
            every_shape = set().union(*keys.values()) - {None}
            if shapes - {None} and shapes != every_shape:
                rules.append("shape " + ", ".join(sorted(shapes)) + " only")
            if sub:
                text += " (table below)"
            rows_of.setdefault(table, []).append(
                (path, kind, unit or "-", default, "; ".join(rules) or "-", text))
    for p in META:
        if p not in used_meta:
            problems.append(f"{p}: in parlbm.scene_docs.META but no such key in the validator")
    if problems:
        raise RuntimeError("scene reference out of step with parlbm.scene:\n  " + "\n  ".join(problems))

    out = [
        "# Scene reference",
        "",
        "<!-- generated by `python -m parlbm.scene_docs` from the validator in parlbm/scene.py; do not edit."
        " tests/test_docs.py fails when this file differs from what the generator writes. -->",
        "",
        "A scene is a TOML file in SI units (`jobs/scenes/` has ready ones). Every key can be overridden on",
        "the command line with `--set KEY=VALUE` (the value parsed as TOML, e.g. `--set domain.dx=0.002`,",
        "`--set fluid.fill[0].max=[0.1,0.008,0.2]`); overrides go through the same rules as the file.",
        "A key not listed here, a wrong type or a value outside its rule is refused before anything runs",
        "(exit code 2) with the key path, the value and the rule, e.g.",
        "`scene error: fluid.viscosity = -0.001: must be > 0`.",
        "",
        "`[]` stands for an entry of an array of tables (`[[fluid.fill]]` is `fluid.fill[]`; in `--set`,",
        "`fluid.fill[0]`); `<face>` for any of x_min, x_max, y_min, y_max, z_min, z_max. Default",
        "\"required\": the key must be given; \"absent\": the key is optional and has no value when left out.",
        "Units \"lattice\": lattice units (relaxation times).",
        "",
        "Beyond the per-key rules: the stability limits (lattice velocity, relaxation time, Mach",
        "number) are checked by `python -m parlbm check SCENE.toml` and by `run` (exit code 3); the",
        "initial particle placement is checked when a scene file is read (overlaps and particles",
        "cutting into walls or obstacles are refused, or pushed apart with",
        "`particles.relax_overlaps = true`); a scene with both `[fluid]` and `[particles]` is refused",
        "by `run` and `check` (no fluid-particle coupling yet).",
    ]
    for table, rows in rows_of.items():
        title = "top level" if not table else f"[{table}]"
        out += ["", f"## {title}", "", "| key | type | unit | default | rule | meaning |", "|---|---|---|---|---|---|"]
        for path, kind, unit, default, rule, text in rows:
            out.append("| " + " | ".join(_cell(x) for x in (f"`{path}`", kind, unit, default, rule, text)) + " |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    text = generate()
    if "--check" in argv:
        if not DOC.exists() or DOC.read_text() != text:
            print(f"{DOC} is out of date: run python -m parlbm.scene_docs", file=sys.stderr)
            return 1
        return 0
    DOC.parent.mkdir(exist_ok=True)
    DOC.write_text(text)
    print(f"wrote {DOC}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
