"""Small scenes for the fluid tests, built as dicts (SI units chosen so lattice values are round)."""
import copy


def channel(H=16, tau=0.8, collision="trt", magic=None, g_lat=1e-6, wall_velocity=None, nx=4):
    """Plane channel: periodic x and y, walls at z (bounce-back), gravity along x.

    dx = 1 mm, dt = 1 ms, so lattice velocity = u (m/s) and nu_lat = nu * 1e3.
    """
    dx, dt = 1e-3, 1e-3
    nu_lat = (tau - 0.5) / 3
    d = {
        "name": "channel",
        "domain": {"size": [nx * dx, dx, H * dx], "dx": dx, "periodic": [True, True, False],
                   "gravity": [g_lat * dx / dt**2, 0.0, 0.0]},
        "time": {"end": 1.0, "dt": dt, "characteristic_velocity": 0.05},
        "fluid": {"density": 1000.0, "rheology": "newtonian", "viscosity": 1000.0 * nu_lat * dx**2 / dt,
                  "collision": collision},
        "boundary": {"z_min": "no_slip", "z_max": "no_slip"},
        "output": {"every": 1.0, "fields": ["velocity"]},
    }
    if magic is not None:
        d["fluid"]["trt_magic"] = magic
    if wall_velocity is not None:
        d["boundary"]["z_max"] = {"type": "velocity", "value": [wall_velocity * dx / dt, 0.0, 0.0]}
    return d


def with_(d, **sections):
    d = copy.deepcopy(d)
    for k, v in sections.items():
        d[k] = v
    return d


def buoyancy_tank():
    """A closed 24 mm box of water 12 mm deep; a 12 mm cube hangs in it from 6 to 18 mm, half
    immersed (solid cells: the cube's faces sit on cell faces, so its submerged volume is
    exact). The water the cube displaces was never there: the fill leaves its cells out."""
    return {"name": "buoyancy",
            "domain": {"size": [0.024, 0.024, 0.024], "dx": 0.001, "periodic": [False, False, False],
                       "gravity": [0, 0, -9.81]},
            "time": {"end": 1.0, "dt": 1e-4},
            "fluid": {"density": 1000.0, "rheology": "newtonian", "viscosity": 3.0, "collision": "trt",
                      "fill": [{"shape": "box", "min": [0, 0, 0], "max": [0.024, 0.024, 0.012]}]},
            "obstacle": [{"name": "block", "shape": "box", "min": [0.006, 0.006, 0.006],
                          "max": [0.018, 0.018, 0.018]}],
            "output": {"every": 1.0, "fields": ["fill"]}}


BUOYANCY_N = 1000.0 * 9.81 * 0.006 * 0.012**2  # rho g V_submerged (Archimedes), N

