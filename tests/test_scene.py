"""Scene validation: every rule with its exact message, overrides, defaults and raw."""
import copy
import json
import re

import pytest

from parlbm.errors import SceneError
from parlbm.scene import Face, apply_overrides, load_scene, scene_from_dict

BASE = {
    "name": "t",
    "domain": {"size": [0.1, 0.05, 0.1], "dx": 0.005, "periodic": [False, True, False],
               "gravity": [0.0, 0.0, -9.81]},
    "time": {"end": 0.1},
    "fluid": {"density": 1000.0, "rheology": "newtonian", "viscosity": 0.1, "collision": "trt",
              "fill": [{"shape": "box", "min": [0.0, 0.0, 0.0], "max": [0.05, 0.05, 0.05]}]},
    "boundary": {"x_min": "no_slip", "z_max": {"type": "velocity", "value": [0.1, 0.0, 0.0]}},
    "obstacle": [{"name": "wall", "shape": "box", "min": [0.08, 0.0, 0.0], "max": [0.09, 0.05, 0.02]}],
    "particles": {
        "material": [{"name": "gravel", "density": 2650.0, "young_modulus": 1e7, "poisson_ratio": 0.3,
                      "restitution": 0.5, "friction": 0.5}],
        "group": [{"material": "gravel", "shape": "sphere", "diameter": 0.01, "count": 10,
                   "region": {"shape": "box", "min": [0.0, 0.0, 0.05], "max": [0.05, 0.05, 0.1]},
                   "placement": "random", "seed": 1}],
        "particle": [{"position": [0.05, 0.025, 0.08], "diameter": 0.01, "material": "gravel"}],
    },
    "output": {"every": 0.01, "fields": ["fill", "velocity"], "particles": True},
    "parallel": {"grid": "auto", "balance": {"every": 100, "threshold": 1.2}},
    "numerics": {"precision": "float64"},
}
DELETE = object()


def mutate(d, path, value):
    """Set (or DELETE) the item at a path like 'a.b[0].c' in a copy-free way; index len appends."""
    keys = []
    for seg in path.split("."):
        name, *idx = re.split(r"\[", seg)
        keys.append(name)
        keys.extend(int(i.rstrip("]")) for i in idx)
    node = d
    for k in keys[:-1]:
        node = node[k]
    last = keys[-1]
    if value is DELETE:
        del node[last]
    elif isinstance(last, int) and last == len(node):
        node.append(value)
    else:
        node[last] = value


def scene_with(*changes):
    d = copy.deepcopy(BASE)
    for path, value in changes:
        mutate(d, path, value)
    return scene_from_dict(d)


def message(*changes) -> str:
    with pytest.raises(SceneError) as exc:
        scene_with(*changes)
    return str(exc.value)


TOP = "name, description, domain, time, fluid, boundary, obstacle, particles, output, parallel, numerics"
FLUID_KEYS = ("density, rheology, viscosity, plastic_viscosity, yield_stress, consistency, flow_index, "
              "collision, les, tau_min, tau_max, trt_magic, fill")
BTYPES = "no_slip, free_slip, periodic, velocity, pressure, outflow"
SPHERE_GROUP = [("particles.group[0].shape", "clump")]
BINGHAM = [("fluid.rheology", "bingham"), ("fluid.viscosity", DELETE)]
CYL = {"name": "post", "shape": "cylinder", "base": [0.05, 0.025, 0.0], "axis": "z", "radius": 0.01, "height": 0.05}
PSD = {"diameters": [0.01, 0.02], "mass_fractions": [0.5, 0.5]}

CASES = [
    # unknown keys
    ([("colour", "red")], f'scene error: colour = "red": unknown key (allowed: {TOP})'),
    ([("fluid.viscosty", 0.001)], f"scene error: fluid.viscosty = 0.001: unknown key (allowed: {FLUID_KEYS})"),
    ([("domain.origin", [0, 0, 0])],
     "scene error: domain.origin = [0, 0, 0]: unknown key (allowed: size, dx, periodic, gravity)"),
    ([("fluid.fill[0].radius", 0.1)],
     'scene error: fluid.fill[0].radius = 0.1: unknown key (allowed for shape "box": shape, min, max)'),
    ([("boundary.top", "no_slip")], 'scene error: boundary.top = "no_slip": unknown key '
                                    "(allowed: x_min, x_max, y_min, y_max, z_min, z_max, material)"),
    ([("particles.material[0].colour", "grey")], 'scene error: particles.material[0].colour = "grey": unknown key '
     "(allowed: name, density, young_modulus, poisson_ratio, restitution, friction)"),
    ([("output.format", "vtk")], 'scene error: output.format = "vtk": unknown key (allowed: every, fields, particles, '
     "checkpoint_every, series_every, region, stride, precision, compression, compression_level, report)"),
    # missing required keys
    ([("domain.dx", DELETE)], "scene error: domain.dx: required key is missing"),
    ([("domain.size", DELETE)], "scene error: domain.size: required key is missing"),
    ([("domain", DELETE)], "scene error: domain: required key is missing"),
    ([("time", DELETE)], "scene error: time: required key is missing"),
    ([("time.end", DELETE)], "scene error: time.end: required key is missing"),
    ([("fluid.density", DELETE)], "scene error: fluid.density: required key is missing"),
    ([("obstacle[0].name", DELETE)], "scene error: obstacle[0].name: required key is missing"),
    ([("obstacle[0].max", DELETE)], "scene error: obstacle[0].max: required key is missing"),
    ([("fluid.fill[0].shape", DELETE)], "scene error: fluid.fill[0].shape: required key is missing"),
    ([("particles.material[0].young_modulus", DELETE)],
     "scene error: particles.material[0].young_modulus: required key is missing"),
    ([("particles.group[0].region", DELETE)], "scene error: particles.group[0].region: required key is missing"),
    ([("particles.material", DELETE)],
     "scene error: particles.material: required key is missing (at least one [[particles.material]])"),
    ([("particles.particle[0].position", DELETE)],
     "scene error: particles.particle[0].position: required key is missing"),
    # wrong types
    ([("domain.dx", "0.005")], 'scene error: domain.dx = "0.005": must be a number'),
    ([("domain.dx", True)], "scene error: domain.dx = true: must be a number"),
    ([("domain.dx", float("inf"))], "scene error: domain.dx = inf: must be a finite number"),
    ([("name", 3)], "scene error: name = 3: must be a string"),
    ([("name", "a/b")], 'scene error: name = "a/b": must be a non-empty name without path separators'),
    ([("fluid.rheology", 1)], "scene error: fluid.rheology = 1: must be a string"),
    ([("domain.size", [0.1, 0.05])], "scene error: domain.size = [0.1, 0.05]: must be a list of 3 numbers"),
    ([("domain.gravity", [0, 0, "down"])], 'scene error: domain.gravity = [0, 0, "down"]: must be a list of 3 numbers'),
    ([("domain.periodic", [True, False])], "scene error: domain.periodic = [true, false]: must be a list of 3 booleans"),
    ([("output.particles", "yes")], 'scene error: output.particles = "yes": must be a boolean'),
    ([("fluid", 3)], "scene error: fluid = 3: must be a table"),
    ([("output", [1])], "scene error: output = [1]: must be a table"),
    ([("parallel.balance.every", 1.5)], "scene error: parallel.balance.every = 1.5: must be an integer"),
    ([("obstacle", {"name": "a"})], 'scene error: obstacle = {name = "a"}: must be a list of tables ([[obstacle]])'),
    ([("output.fields", "fill")], 'scene error: output.fields = "fill": must be a list of strings'),
    # > 0
    ([("fluid.density", 0)], "scene error: fluid.density = 0: must be > 0"),
    ([("fluid.viscosity", -0.001)], "scene error: fluid.viscosity = -0.001: must be > 0"),
    ([("domain.dx", -0.005)], "scene error: domain.dx = -0.005: must be > 0"),
    ([("domain.size[1]", 0)], "scene error: domain.size[1] = 0: must be > 0"),
    ([("time.end", 0.0)], "scene error: time.end = 0: must be > 0"),
    ([("time.dt", -1e-4)], "scene error: time.dt = -0.0001: must be > 0"),
    ([("time.characteristic_velocity", 0)], "scene error: time.characteristic_velocity = 0: must be > 0"),
    # dx against the domain
    ([("domain.dx", 0.06)], "scene error: domain.dx = 0.06: must be <= the smallest domain size (0.05 m)"),
    ([("domain.size", [0.099, 0.05, 0.099]), ("domain.dx", 0.003)],
     "scene error: domain.size[1] = 0.05: not a whole number of cells of dx = 0.003 (16.6667 cells)"),
    # regions outside the domain, min >= max
    ([("fluid.fill[0].max[0]", 0.2)], "scene error: fluid.fill[0].max[0] = 0.2: outside the domain (0 <= x <= 0.1 m)"),
    ([("obstacle[0].min[2]", -0.01)], "scene error: obstacle[0].min[2] = -0.01: outside the domain (0 <= z <= 0.1 m)"),
    ([("fluid.fill[0]", {"shape": "sphere", "center": [0.05, 0.06, 0.05], "radius": 0.01})],
     "scene error: fluid.fill[0].center[1] = 0.06: outside the domain (0 <= y <= 0.05 m)"),
    ([("fluid.fill[0]", {"shape": "cone", "base": [0.05, 0.025, 0.2], "radius": 0.01, "height": 0.02})],
     "scene error: fluid.fill[0].base[2] = 0.2: outside the domain (0 <= z <= 0.1 m)"),
    ([("particles.group[0].region.max[2]", 0.11)],
     "scene error: particles.group[0].region.max[2] = 0.11: outside the domain (0 <= z <= 0.1 m)"),
    ([("particles.particle[0].position[0]", 0.15)],
     "scene error: particles.particle[0].position[0] = 0.15: outside the domain (0 <= x <= 0.1 m)"),
    ([("output.region", {"min": [0, 0, 0], "max": [0.2, 0.05, 0.1]})],
     "scene error: output.region.max[0] = 0.2: outside the domain (0 <= x <= 0.1 m)"),
    ([("fluid.fill[0].max[0]", 0.0)], "scene error: fluid.fill[0].max[0] = 0: must be > min[0] = 0"),
    ([("obstacle[0].max[0]", 0.07)], "scene error: obstacle[0].max[0] = 0.07: must be > min[0] = 0.08"),
    ([("particles.group[0].region.min[2]", 0.1)],
     "scene error: particles.group[0].region.max[2] = 0.1: must be > min[2] = 0.1"),
    ([("fluid.fill[0]", {"shape": "sphere", "center": [0.05, 0.02, 0.05], "radius": 0})],
     "scene error: fluid.fill[0].radius = 0: must be > 0"),
    ([("obstacle[0]", dict(CYL, height=-1))], "scene error: obstacle[0].height = -1: must be > 0"),
    # enums
    ([("fluid.rheology", "bingam")],
     'scene error: fluid.rheology = "bingam": must be one of: newtonian, bingham, herschel_bulkley, power_law'),
    ([("fluid.collision", "mrt")], 'scene error: fluid.collision = "mrt": must be one of: bgk, trt'),
    ([("boundary.x_min", "wall")], f'scene error: boundary.x_min = "wall": must be one of: {BTYPES}'),
    ([("boundary.z_max.type", "moving")], f'scene error: boundary.z_max.type = "moving": must be one of: {BTYPES}'),
    ([("fluid.fill[0].shape", "cube")], 'scene error: fluid.fill[0].shape = "cube": must be one of: box, cylinder, cone, sphere'),
    ([("obstacle[0].shape", "cone")], 'scene error: obstacle[0].shape = "cone": must be one of: box, cylinder, sphere'),
    ([("obstacle[0]", dict(CYL, axis="w"))], 'scene error: obstacle[0].axis = "w": must be one of: x, y, z'),
    ([("particles.group[0].shape", "cube")],
     'scene error: particles.group[0].shape = "cube": must be one of: sphere, tetrahedron, clump'),
    ([("particles.group[0].placement", "grid")],
     'scene error: particles.group[0].placement = "grid": must be one of: lattice, random'),
    ([("particles.group[0].region.shape", "sphere")],
     'scene error: particles.group[0].region.shape = "sphere": must be one of: box'),
    ([("numerics.precision", "float16")], 'scene error: numerics.precision = "float16": must be one of: float64, float32'),
    ([("output.precision", "half")], 'scene error: output.precision = "half": must be one of: float64, float32'),
    ([("output.fields", ["fill", "vorticity"])], 'scene error: output.fields[1] = "vorticity": must be one of: '
     "fill, flag, velocity, density, pressure, viscosity, shear_rate"),
    ([("fluid.les", {"model": "wale"})], 'scene error: fluid.les.model = "wale": must be one of: smagorinsky'),
    # rheology-specific keys
    ([("fluid.viscosity", DELETE)],
     'scene error: fluid.viscosity: required key is missing (rheology "newtonian" needs viscosity)'),
    ([("fluid.yield_stress", 20)],
     'scene error: fluid.yield_stress = 20: not a parameter of rheology "newtonian" (it takes: viscosity)'),
    ([("fluid.rheology", "bingham")],
     'scene error: fluid.viscosity = 0.1: not a parameter of rheology "bingham" (it takes: plastic_viscosity, yield_stress)'),
    (BINGHAM + [("fluid.plastic_viscosity", 0.1)],
     'scene error: fluid.yield_stress: required key is missing (rheology "bingham" needs plastic_viscosity, yield_stress)'),
    (BINGHAM + [("fluid.plastic_viscosity", 0.1), ("fluid.yield_stress", -1.0)],
     "scene error: fluid.yield_stress = -1: must be >= 0"),
    (BINGHAM + [("fluid.plastic_viscosity", 0), ("fluid.yield_stress", 1.0)],
     "scene error: fluid.plastic_viscosity = 0: must be > 0"),
    ([("fluid.rheology", "herschel_bulkley"), ("fluid.viscosity", DELETE), ("fluid.consistency", 1.0),
      ("fluid.yield_stress", 1.0)],
     'scene error: fluid.flow_index: required key is missing '
     '(rheology "herschel_bulkley" needs consistency, flow_index, yield_stress)'),
    ([("fluid.rheology", "power_law"), ("fluid.viscosity", DELETE), ("fluid.consistency", 1.0),
      ("fluid.flow_index", 0.5), ("fluid.yield_stress", 1.0)],
     'scene error: fluid.yield_stress = 1: not a parameter of rheology "power_law" (it takes: consistency, flow_index)'),
    ([("fluid.rheology", "power_law"), ("fluid.viscosity", DELETE), ("fluid.consistency", 1.0),
      ("fluid.flow_index", 0)], "scene error: fluid.flow_index = 0: must be > 0"),
    # periodic axes and faces
    ([("boundary.y_min", "no_slip")],
     'scene error: boundary.y_min = "no_slip": must be "periodic" or absent, because domain.periodic[1] = true'),
    ([("boundary.x_max", "periodic")],
     'scene error: boundary.x_max = "periodic": domain.periodic[0] is false; set it to true for a periodic axis'),
    ([("boundary.z_min", {"type": "periodic"})],
     'scene error: boundary.z_min = {type = "periodic"}: domain.periodic[2] is false; set it to true for a periodic axis'),
    # velocity / pressure faces
    ([("boundary.x_max", "velocity")], 'scene error: boundary.x_max = "velocity": type "velocity" needs a value: '
                                       'write { type = "velocity", value = ... }'),
    ([("boundary.x_max", {"type": "velocity", "value": 1.0})],
     "scene error: boundary.x_max.value = 1: must be a list of 3 numbers"),
    ([("boundary.x_max", {"type": "pressure", "value": [1, 2, 3]})],
     "scene error: boundary.x_max.value = [1, 2, 3]: must be a number"),
    ([("boundary.x_max", {"type": "pressure"})], "scene error: boundary.x_max.value: required key is missing"),
    ([("boundary.x_max", {"type": "no_slip", "value": 1.0})],
     'scene error: boundary.x_max.value = 1: only for type "velocity" or "pressure"'),
    ([("boundary.x_max", {"type": "pressure", "value": 1.0, "unit": "Pa"})],
     'scene error: boundary.x_max.unit = "Pa": unknown key (allowed: type, value)'),
    ([("boundary.x_max", 3)], "scene error: boundary.x_max = 3: must be a string or a table { type = ..., value = ... }"),
    ([("boundary.material", "sand")], 'scene error: boundary.material = "sand": must name a particles.material (defined: gravel)'),
    # relaxation limits, LES, TRT
    ([("fluid.tau_min", 0.5)], "scene error: fluid.tau_min = 0.5: must be > 0.5"),
    ([("fluid.tau_max", 0.505)], "scene error: fluid.tau_max = 0.505: must be > 0.505"),
    ([("fluid.les", {"model": "smagorinsky", "cs": 0})], "scene error: fluid.les.cs = 0: must be > 0"),
    ([("fluid.les", "smagorinsky")], 'scene error: fluid.les = "smagorinsky": must be a table'),
    ([("fluid.trt_magic", 0)], "scene error: fluid.trt_magic = 0: must be > 0"),
    # obstacles
    ([("obstacle[1]", {"name": "wall", "shape": "sphere", "center": [0.05, 0.02, 0.05], "radius": 0.01})],
     'scene error: obstacle[1].name = "wall": duplicate name (also obstacle[0])'),
    ([("obstacle[0]", dict(CYL, center=[0, 0, 0]))], 'scene error: obstacle[0].center = [0, 0, 0]: unknown key '
     '(allowed for shape "cylinder": name, shape, base, axis, radius, height)'),
    # particle materials
    ([("particles.material[0].density", 0)], "scene error: particles.material[0].density = 0: must be > 0"),
    ([("particles.material[0].young_modulus", -1)], "scene error: particles.material[0].young_modulus = -1: must be > 0"),
    ([("particles.material[0].poisson_ratio", 0.5)],
     "scene error: particles.material[0].poisson_ratio = 0.5: must be >= 0 and < 0.5"),
    ([("particles.material[0].poisson_ratio", -0.1)],
     "scene error: particles.material[0].poisson_ratio = -0.1: must be >= 0 and < 0.5"),
    ([("particles.material[0].restitution", 0)], "scene error: particles.material[0].restitution = 0: must be > 0 and <= 1"),
    ([("particles.material[0].restitution", 1.5)],
     "scene error: particles.material[0].restitution = 1.5: must be > 0 and <= 1"),
    ([("particles.material[0].friction", -0.1)], "scene error: particles.material[0].friction = -0.1: must be >= 0"),
    ([("particles.material[1]", {"name": "gravel", "density": 1.0, "young_modulus": 1.0})],
     'scene error: particles.material[1].name = "gravel": duplicate name (also particles.material[0])'),
    # particle groups
    ([("particles.group[0].material", "sand")],
     'scene error: particles.group[0].material = "sand": must name a particles.material (defined: gravel)'),
    (SPHERE_GROUP, "scene error: particles.group[0].components: required key is missing"),
    (SPHERE_GROUP + [("particles.group[0].components", [[0, 0, 0]])], "scene error: particles.group[0].components = "
     "[[0, 0, 0]]: must be a non-empty list of [x, y, z, r] (4 numbers each)"),
    (SPHERE_GROUP + [("particles.group[0].components", [[0, 0, 0, 0.5], [0.5, 0, 0, 0]])],
     "scene error: particles.group[0].components[1][3] = 0: must be > 0"),
    ([("particles.group[0].components", [[0, 0, 0, 0.5]])],
     'scene error: particles.group[0].components = [[0, 0, 0, 0.5]]: only for shape = "clump"'),
    ([("particles.group[0].diameter", 0)], "scene error: particles.group[0].diameter = 0: must be > 0"),
    ([("particles.group[0].psd", PSD)], "scene error: particles.group[0].psd = {diameters = [0.01, 0.02], "
     "mass_fractions = [0.5, 0.5]}: give exactly one of diameter, psd (diameter is also set)"),
    ([("particles.group[0].diameter", DELETE)],
     "scene error: particles.group[0].diameter: required key is missing (give exactly one of diameter, psd)"),
    ([("particles.group[0].diameter", DELETE), ("particles.group[0].psd", dict(PSD, mass_fractions=[0.5, 0.4]))],
     "scene error: particles.group[0].psd.mass_fractions = [0.5, 0.4]: must sum to 1 (sum = 0.9)"),
    ([("particles.group[0].diameter", DELETE), ("particles.group[0].psd", dict(PSD, mass_fractions=[1.0]))],
     "scene error: particles.group[0].psd.mass_fractions = [1]: must have one entry per diameter (1 != 2)"),
    ([("particles.group[0].diameter", DELETE), ("particles.group[0].psd", dict(PSD, diameters=[0.01, -0.02]))],
     "scene error: particles.group[0].psd.diameters[1] = -0.02: must be > 0"),
    ([("particles.group[0].volume_fraction", 0.3)], "scene error: particles.group[0].volume_fraction = 0.3: "
     "give exactly one of count, volume_fraction (count is also set)"),
    ([("particles.group[0].count", DELETE)],
     "scene error: particles.group[0].count: required key is missing (give exactly one of count, volume_fraction)"),
    ([("particles.group[0].count", 0)], "scene error: particles.group[0].count = 0: must be >= 1"),
    ([("particles.group[0].count", 2.5)], "scene error: particles.group[0].count = 2.5: must be an integer"),
    ([("particles.group[0].count", DELETE), ("particles.group[0].volume_fraction", 1.2)],
     "scene error: particles.group[0].volume_fraction = 1.2: must be > 0 and < 1"),
    ([("particles.group[0].seed", "a")], 'scene error: particles.group[0].seed = "a": must be an integer'),
    ([("particles.group[0].seed", -1)], "scene error: particles.group[0].seed = -1: must be >= 0"),
    ([("particles.group", {"a": 1})],
     "scene error: particles.group = {a = 1}: must be a list of tables ([[particles.group]])"),
    ([("particles.particle[0].diameter", 0)], "scene error: particles.particle[0].diameter = 0: must be > 0"),
    ([("particles.particle[0].material", "sand")],
     'scene error: particles.particle[0].material = "sand": must name a particles.material (defined: gravel)'),
    # output
    ([("output.every", 0)], "scene error: output.every = 0: must be > 0"),
    ([("output.checkpoint_every", -1)], "scene error: output.checkpoint_every = -1: must be > 0"),
    ([("output.series_every", 0)], "scene error: output.series_every = 0: must be > 0"),
    ([("output.stride", 0)], "scene error: output.stride = 0: must be >= 1"),
    ([("output.region", {"min": [0.0, 0.0, 0.0], "max": [0.002, 0.05, 0.1]})],
     "scene error: output.region.max[0] = 0.002: the box [0, 0.002] m along x holds no cell centre "
     "(dx = 0.005 m): make it at least one cell wide"),
    ([("output.compression", "lzf")], 'scene error: output.compression = "lzf": must be one of: none, gzip'),
    ([("output.compression_level", 5)],
     'scene error: output.compression_level = 5: needs output.compression = "gzip"'),
    ([("output.compression", "gzip"), ("output.compression_level", 10)],
     "scene error: output.compression_level = 10: must be <= 9 (gzip levels 1..9)"),
    ([("output.compression", "gzip"), ("output.compression_level", 0)],
     "scene error: output.compression_level = 0: must be >= 1"),
    ([("output.fields", []), ("output.particles", False)],
     "scene error: output.fields = []: is empty and there are no particles to write "
     "(output.particles = true with [particles]): snapshots would hold nothing"),
    ([("fluid", DELETE), ("boundary.z_max", "no_slip")],
     'scene error: output.fields[0] = "fill": a scene without [fluid] has only the "flag" field '
     "(obstacles); particles are written with output.particles"),
    # parallel
    ([("parallel.grid", [2, 0, 1])], 'scene error: parallel.grid = [2, 0, 1]: must be "auto" or a list of 3 positive integers'),
    ([("parallel.grid", "manual")], 'scene error: parallel.grid = "manual": must be "auto" or a list of 3 positive integers'),
    ([("parallel.balance.threshold", 1.0)], "scene error: parallel.balance.threshold = 1: must be > 1"),
    ([("parallel.balance.every", 0)], "scene error: parallel.balance.every = 0: must be >= 1"),
]


@pytest.mark.parametrize("changes,expected", CASES, ids=[c[1][13:60] for c in CASES])
def test_rule_message(changes, expected):
    assert message(*changes) == expected


def test_base_scene_resolves_defaults_and_faces():
    s = scene_with()
    assert s.has_fluid and s.free_surface and s.has_particles
    assert s.boundary["x_min"] == Face("no_slip") and s.boundary["x_max"] == Face("no_slip")
    assert s.boundary["y_min"] == Face("periodic") and s.boundary["y_max"] == Face("periodic")
    assert s.boundary["z_max"] == Face("velocity", (0.1, 0.0, 0.0))
    assert set(s.boundary) == {"x_min", "x_max", "y_min", "y_max", "z_min", "z_max"}
    assert s.wall_material == "gravel"
    assert s.fluid.trt_magic == pytest.approx(3 / 16) and s.fluid.les is None
    assert s.domain.size == (0.1, 0.05, 0.1) and s.domain.periodic == (False, True, False)
    assert s.obstacles[0].name == "wall" and s.obstacles[0].region.max == (0.08 + 0.01, 0.05, 0.02)
    assert s.particles.groups[0].count == 10 and s.particles.particles[0].velocity == (0.0, 0.0, 0.0)
    assert s.parallel.balance.every == 100 and s.output.stride == 1


def test_raw_is_resolved_json_and_round_trips():
    s = scene_with()
    raw = json.loads(json.dumps(s.raw))
    assert raw["boundary"]["y_min"] == "periodic" and raw["fluid"]["trt_magic"] == pytest.approx(3 / 16)
    assert raw["output"]["precision"] == "float64" and raw["boundary"]["material"] == "gravel"
    assert scene_from_dict(raw) == s


def test_output_options_resolve():
    s = scene_with(("output.region", {"min": [0.01, 0.0, 0.02], "max": [0.051, 0.05, 0.1]}),
                   ("output.stride", 2), ("output.compression", "gzip"), ("output.precision", "float32"))
    o = s.output
    assert (o.stride, o.compression, o.compression_level, o.precision) == (2, "gzip", 4, "float32")
    # cells whose centres lie in the box: x centres 0.0125 .. 0.0475, z 0.0225 .. 0.0975
    assert o.region_cells(0.005, (20, 10, 20)) == ((2, 0, 4), (10, 10, 20))
    assert scene_with().output.region_cells(0.005, (20, 10, 20)) == ((0, 0, 0), (20, 10, 20))
    assert scene_with().output.compression == "none"
    dry = scene_with(("fluid", DELETE), ("boundary.z_max", "no_slip"), ("output.fields", []))
    assert dry.output.fields == () and dry.output.particles


def test_input_dict_is_not_modified():
    d = copy.deepcopy(BASE)
    scene_from_dict(d, ["domain.dx=0.0025"])
    assert d == BASE


def test_minimal_and_dry_scenes():
    s = scene_from_dict({"domain": {"size": [1, 1, 1], "dx": 0.1}, "time": {"end": 1}})
    assert s.name == "scene" and not s.has_fluid and not s.free_surface and not s.has_particles
    assert s.domain.gravity == (0.0, 0.0, -9.81)
    assert all(f.type == "no_slip" for f in s.boundary.values())
    assert s.output.fields == ("flag",) and s.output.every == pytest.approx(0.1)
    full = scene_with(("fluid.fill", DELETE))
    assert full.has_fluid and not full.free_surface


def test_fill_cylinder_follows_gravity():
    s = scene_with(("fluid.fill[0]", {"shape": "cylinder", "base": [0.05, 0.025, 0.0], "radius": 0.01, "height": 0.03}))
    r = s.fluid.fill[0]
    assert r.direction == (-0.0, -0.0, 1.0)
    lo, hi = r.bounds()
    assert lo == pytest.approx((0.04, 0.015, 0.0)) and hi == pytest.approx((0.06, 0.035, 0.03))


def test_other_rheologies_and_options():
    s = scene_with(*BINGHAM, ("fluid.plastic_viscosity", 0.1), ("fluid.yield_stress", 20),
                   ("fluid.les", {"cs": 0.15}), ("fluid.collision", "bgk"))
    assert s.fluid.plastic_viscosity == 0.1 and s.fluid.yield_stress == 20.0 and s.fluid.viscosity is None
    assert s.fluid.les.model == "smagorinsky" and s.fluid.les.cs == 0.15
    g = scene_with(*SPHERE_GROUP, ("particles.group[0].components", [[0, 0, 0, 0.5], [0.5, 0, 0, 0.5]]),
                   ("particles.group[0].diameter", DELETE), ("particles.group[0].psd", PSD),
                   ("particles.group[0].count", DELETE), ("particles.group[0].volume_fraction", 0.3))
    grp = g.particles.groups[0]
    assert grp.components[1] == (0.5, 0.0, 0.0, 0.5) and grp.psd.diameters == (0.01, 0.02)
    assert grp.volume_fraction == 0.3 and grp.count is None and grp.diameter is None
    p = scene_with(("boundary.x_max", {"type": "pressure", "value": 100}), ("parallel.grid", [2, 1, 1]))
    assert p.boundary["x_max"] == Face("pressure", 100.0) and p.parallel.grid == (2, 1, 1)


# ----------------------------------------------------------------------------- overrides


def test_override_types():
    s = scene_from_dict(BASE, ["domain.dx=0.0025", "output.particles=false", 'name="other"',
                               "parallel.grid=[1, 2, 1]", 'fluid.les={model="smagorinsky", cs=0.2}',
                               "fluid.collision=bgk"])
    assert s.domain.dx == 0.0025 and s.output.particles is False and s.name == "other"
    assert s.parallel.grid == (1, 2, 1) and s.fluid.les.cs == 0.2 and s.fluid.collision == "bgk"


def test_override_bare_identifier_and_rheology_switch():
    d = copy.deepcopy(BASE)
    del d["fluid"]["viscosity"]
    s = scene_from_dict(d, ["fluid.rheology=bingham", "fluid.plastic_viscosity=0.2", "fluid.yield_stress=20"])
    assert s.fluid.rheology == "bingham" and s.fluid.plastic_viscosity == 0.2 and s.fluid.yield_stress == 20.0


def test_override_nested_and_new_subtables():
    d = copy.deepcopy(BASE)
    del d["parallel"]
    s = scene_from_dict(d, ["parallel.balance.every=50", "fluid.les.cs=0.15", "fluid.fill[0].max[2]=0.04",
                            "obstacle[0].name=barrier"])
    assert s.parallel.balance.every == 50 and s.parallel.balance.threshold == 1.15
    assert s.fluid.les.cs == 0.15 and s.fluid.les.model == "smagorinsky"
    assert s.fluid.fill[0].max == (0.05, 0.05, 0.04) and s.obstacles[0].name == "barrier"


@pytest.mark.parametrize("item,expected", [
    ("domain.dx=0.0.1", "scene error: --set domain.dx=0.0.1: value is not valid TOML"),
    ("name=hello world", "scene error: --set name=hello world: value is not valid TOML"),
    ("domain.dx", "scene error: --set domain.dx: expected KEY=VALUE"),
    ("domain..dx=1", "scene error: --set domain..dx=1: invalid key path 'domain..dx'"),
    ("domain.dx.foo=1", "scene error: --set domain.dx.foo=1: domain.dx is not a table"),
    ("obstacle[3].name=x", "scene error: --set obstacle[3].name=x: obstacle[3] does not exist"),
    ("fluid.viscosty=1", f"scene error: fluid.viscosty = 1: unknown key (allowed: {FLUID_KEYS})"),
    ("fluid.viscosity=-1", "scene error: fluid.viscosity = -1: must be > 0"),
    ("fluid.yield_stress=20",
     'scene error: fluid.yield_stress = 20: not a parameter of rheology "newtonian" (it takes: viscosity)'),
    ("fluid.rheology=bingham",
     'scene error: fluid.viscosity = 0.1: not a parameter of rheology "bingham" (it takes: plastic_viscosity, yield_stress)'),
    ("newsection.a.b=1", "scene error: newsection = {a = {b = 1}}: unknown key (allowed: " + TOP + ")"),
    ("domain.dx=x", 'scene error: domain.dx = "x": must be a number'),
])
def test_override_errors(item, expected):
    with pytest.raises(SceneError) as exc:
        scene_from_dict(BASE, [item])
    assert str(exc.value) == expected


def test_apply_overrides_indices():
    d = {"a": [1, 2, 3]}
    assert apply_overrides(d, ["a[1]=5", "b.c=true"]) == {"a": [1, 5, 3], "b": {"c": True}}


# ----------------------------------------------------------------------------- files


def test_load_scene_file(tmp_path):
    p = tmp_path / "my_scene.toml"
    p.write_text('[domain]\nsize = [0.1, 0.1, 0.1]\ndx = 0.01\n[time]\nend = 1.0\n')
    s = load_scene(p, ["time.end=2.0"])
    assert s.name == "my_scene" and s.time.end == 2.0


def test_load_scene_bad_files(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[domain\n")
    with pytest.raises(SceneError, match=r"^scene error: .*bad\.toml: invalid TOML: "):
        load_scene(p)
    with pytest.raises(SceneError, match=r"^scene error: cannot read .*missing\.toml"):
        load_scene(tmp_path / "missing.toml")
