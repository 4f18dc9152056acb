"""Generated D3Q19 stream-collide kernels with a per-cell relaxation time (rheology, LES).

Same layout, pull streaming, run/chunk loop and constant population offsets as
`parlbm.kernels.codegen` (read its docstring): F[(copy * 19 + q) * G + n], cells x fastest.
Per cell, after the pull and the moments, the kernel forms the force-corrected
non-equilibrium momentum flux P = Pi^neq + (uF + Fu)/2 (six components), |P|, and
A = (3/sqrt 2) |P| / rho, solves the model for tau (parlbm.rheology: tau_closed for
Newtonian+LES / Bingham, tau_newton for Herschel-Bulkley / power law, inlined), clips it to
[tau_min, tau_max], stores it in `tau[n]` (the next step's Newton start and the output
field) and collides with TRT (omega+ = 1/tau, tau- = 1/2 + Lambda/(tau - 1/2)) or BGK.

Signature of both kernels:  k(F, run_start, run_len, chunk, tau, clipped, params, gx, gy, gz)
  tau: float64[G] over the ghosted block (state: previous tau in, new tau out; only run
  cells are touched); clipped: int64[chunk.shape[0] - 1], receives the number of clipped
  cells of each chunk (written, not accumulated; no atomics, deterministic); params: float64
  array, layout parlbm.rheology.P_*; gx, gy, gz: body acceleration (Guo force rho g).

The model, collision (trt/bgk), whether LES is on and the power modes of the Newton solve
(parlbm.rheology.newton_modes: flow indices 1/3, 1/2, 1, 3/2, 2 need no pow() and vectorise)
are compile-time choices (one module per combination and shape); all constants are runtime
params, so changing a yield stress or K recompiles nothing (changing n may change the mode). The collision arithmetic is the constant-tau kernel's expression for
expression, so a Newtonian fluid through this path (cs = 0) is bit-identical to it.
"""
from __future__ import annotations

import hashlib
import os

from parlbm.kernels.codegen import collide_lines, load_generated, pull_and_moments_lines, run_loop_lines, wrap_lines
from parlbm.lattice import C
from parlbm import rheology as _rheology
from parlbm.rheology import newton_modes

_LOADED: dict = {}
_AXES = "xyz"


def _second_moment(a: int, b: int) -> str:
    """sum_q c_qa c_qb f_q as source text."""
    pos = [f"f{q}" for q in range(19) if C[q][a] * C[q][b] == 1]
    neg = [f"f{q}" for q in range(19) if C[q][a] * C[q][b] == -1]
    s = "(" + " + ".join(pos) + ")"
    if neg:
        s = "(" + s + " - (" + " + ".join(neg) + "))"
    return s


def _tau_lines(model: str, les: bool, modes) -> list[str]:
    cs2 = "cs2" if les else "0.0"
    if model == "newtonian":
        return [f"            tu = tau_closed(A, rho, tau0, 0.0, {cs2})"]
    if model == "bingham":
        return [f"            tu = tau_closed(A, rho, tau0, tauy, {cs2})"]
    if model in ("herschel_bulkley", "power_law"):
        ty = "tauy" if model == "herschel_bulkley" else "0.0"
        em, im = modes
        return [f"            tu = tau_newton(A, rho, tau[n], {ty}, K, nidx, {cs2}, {em}, {im})"]
    raise ValueError(f"unknown rheology {model!r}")


def _kernel_src(name: str, lay, src: int, dst: int, model: str, bgk: bool, les: bool, modes,
                prefetch: bool) -> str:
    G = lay[2]
    L = [
        "@numba.njit(parallel=True, cache=True, error_model='numpy')",
        f"def {name}(F, run_start, run_len, chunk, wrap, tau, clipped, params, gx, gy, gz):",
        f'    """Reads F[{src}-copy] at pull neighbours; writes F[{dst}-copy] and tau of run cells;',
        '    clipped[c] = clipped cells of chunk c. Rheology: ' + model + (" + LES" if les else "")
        + (", BGK" if bgk else ", TRT") + '."""',
        f"    tmin = params[{_rheology.P_TAU_MIN}]",
        f"    tmax = params[{_rheology.P_TAU_MAX}]",
        f"    magic = params[{_rheology.P_MAGIC}]",
        f"    tau0 = params[{_rheology.P_TAU0}]",
        f"    tauy = params[{_rheology.P_TAU_Y}]",
        f"    K = params[{_rheology.P_K}]",
        f"    nidx = params[{_rheology.P_N}]",
        f"    cs2 = params[{_rheology.P_CS2}]",
    ]
    L.extend(run_loop_lines(lay, src, dst, prefetch, per_chunk=("      cnt = 0",)))
    a = L.append
    L.extend(pull_and_moments_lines(lay, src))
    # P = Pi^neq + (uF + Fu)/2
    a("            third = rho * (1.0 / 3.0)")
    for ax, v in enumerate(_AXES):
        a(f"            p{v}{v} = {_second_moment(ax, ax)} - third - rho * u{v} * u{v} + u{v} * F{v}")
    for a1, a2 in ((0, 1), (0, 2), (1, 2)):
        v, w = _AXES[a1], _AXES[a2]
        a(f"            p{v}{w} = {_second_moment(a1, a2)} - rho * u{v} * u{w} + 0.5 * (u{v} * F{w} + u{w} * F{v})")
    a("            pn = math.sqrt(pxx * pxx + pyy * pyy + pzz * pzz + 2.0 * (pxy * pxy + pxz * pxz + pyz * pyz))")
    a(f"            A = {_rheology.A_OF_PNORM!r} * pn * irho")
    L.extend(_tau_lines(model, les, modes))
    a("            tt = min(max(tu, tmin), tmax)")
    a("            cnt += 1 if (tu < tmin) | (tu > tmax) else 0")
    a("            tau[n] = tt")
    a("            omp = 1.0 / tt")
    if bgk:
        a("            omm = omp")
    else:
        a("            omm = 1.0 / (0.5 + magic / (tt - 0.5))")
    a("            sp = 1.0 - 0.5 * omp")
    a("            sm = 1.0 - 0.5 * omm")
    L.extend(collide_lines(G, dst))
    L.extend(wrap_lines(lay, dst))
    a("      clipped[c] = cnt")
    return "\n".join(L) + "\n"


def _variant(rheology) -> tuple:
    """(model, bgk, les, newton power modes): what the generated code depends on."""
    modes = newton_modes(rheology.n) if rheology.model in ("herschel_bulkley", "power_law") else (0, 0)
    return (rheology.model, rheology.collision == "bgk", rheology.cs > 0.0 or rheology.model == "newtonian", modes)


def module_source(lay, rheology, prefetch: bool = True) -> str:
    model, bgk, les, modes = _variant(rheology)
    head = (
        '"""Generated by parlbm.kernels.codegen_rheology for the layout (nx, ny, copy stride) '
        f'{tuple(int(s) for s in lay)}, rheology {model}, {"bgk" if bgk else "trt"}, les={les}. Do not edit."""\n'
        "import math\n\nimport numba\nimport numpy as np\n\n"
        "from parlbm.kernels.prefetch import prefetch_read, prefetch_write\n"
        "from parlbm.rheology import tau_closed, tau_newton\n\n\n"
    )
    return (head + _kernel_src("rheology_01", lay, 0, 1, model, bgk, les, modes, prefetch) + "\n\n"
            + _kernel_src("rheology_10", lay, 1, 0, model, bgk, les, modes, prefetch))


def _gen_hash() -> str:
    h = hashlib.sha1()
    for path in (__file__, _rheology.__file__,  # the kernels inline rheology.py's functions
                 os.path.join(os.path.dirname(__file__), "prefetch.py")):
        with open(path, "rb") as fh:
            h.update(fh.read())
    return h.hexdigest()[:10]


def rheology_kernels(lay, rheology, prefetch: bool = True):
    """(kernel reading copy 0 -> writing copy 1, kernel 1 -> 0) for a layout (nx, ny, copy
    stride: codegen.layout) and a
    parlbm.rheology.Rheology. Newtonian models always get the LES code path (a Newtonian
    Rheology exists only for LES; with cs = 0 it reproduces the constant-tau kernel).
    `prefetch`: see codegen.wants_prefetch."""
    lay = tuple(int(s) for s in lay)
    var = _variant(rheology)
    key = (lay, bool(prefetch)) + var
    if key in _LOADED:
        return _LOADED[key]
    src = module_source(lay, rheology, prefetch)
    tag = hashlib.sha1(src.encode()).hexdigest()[:10]
    model, bgk, les, modes = var
    modname = (f"parlbm_rh_{lay[0]}_{lay[1]}_g{lay[2]}_{model}_{'bgk' if bgk else 'trt'}"
               f"{'_les' if les else ''}_p{modes[0]}{modes[1]}_{_gen_hash()}_{tag}")
    mod = load_generated(modname, src)
    _LOADED[key] = (mod.rheology_01, mod.rheology_10)
    return _LOADED[key]
