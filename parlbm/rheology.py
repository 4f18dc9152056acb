"""Local relaxation time tau(x, t) for non-Newtonian rheologies and the Smagorinsky LES model.

Everything here is in lattice units (dx = dt = 1, reference density 1, c_s^2 = 1/3) unless a
name ends in `_si`. The generated kernels of `parlbm.kernels.codegen_rheology` inline the
model functions below; `local_tau` is the one-call entry point for other kernels (e.g. the
free-surface interface kernel).

Strain rate from the populations (REFERENCES.md, Rheology; Krueger et al. 2017, sec. 6.3)
------------------------------------------------------------------------------------------
With Guo forcing, pre-collision populations f_i (after streaming), u = (sum f c + F/2)/rho and
f^eq(rho, u), the Chapman-Enskog viscous stress is

    sigma_ab = -(1 - 1/(2 tau)) [Pi^neq_ab + (u_a F_b + u_b F_a)/2],
    Pi^neq_ab = sum_i c_ia c_ib (f_i - f_i^eq) = sum_i c_ia c_ib f_i - rho/3 delta_ab - rho u_a u_b.

Since sigma = 2 rho nu S with nu = (tau - 1/2)/3, and (tau - 1/2)/tau = 1 - 1/(2 tau):

    S_ab = -3/(2 rho tau) P_ab,    P_ab = Pi^neq_ab + (u_a F_b + u_b F_a)/2.

This is the REFERENCES formula with the Guo forcing correction included. Justification: in a
uniform flow accelerated by a uniform force (no strain at all) the non-equilibrium moment
settles at Pi^neq = -(uF + Fu)/2 (fixed point of N' = (1 - 1/tau) N - (uF + Fu)/(2 tau)), so
P = 0 exactly while the uncorrected Pi^neq reports a spurious shear rate ~ |u| |F| / (rho tau)
(tests/test_rheology.py checks both). The correction costs six multiply-adds per cell.

Shear rate gamma_dot = sqrt(2 S:S) = A / tau with

    A = 3 sqrt(2) |P| / (2 rho) = (3/sqrt 2) |P| / rho,     |P| = sqrt(P:P) (Frobenius),

so `A` (a shear rate times tau, known before tau is) is what every model below starts from.
tau relaxes the even moments (TRT: tau = tau_plus), so Pi^neq and this relation use tau_plus.

Self-consistent local solve
---------------------------
tau depends on gamma_dot and gamma_dot = A/tau on tau. Written as a stress balance: the lattice
gives |sigma| := sqrt(sigma:sigma / 2) = rho nu gamma_dot = rho (A - gamma_dot/2)/3 (linear,
decreasing in gamma_dot), the model gives a stress increasing in gamma_dot,

    sigma_model(g) = tau_y + K g^n + rho cs^2 g^2     (Smagorinsky: nu_t = cs^2 gamma_dot, Delta = 1)

(Newtonian: tau_y = 0, K g^n = rho nu g; Bingham: K g^n = rho nu_p g; power law: tau_y = 0).
The root g of h(g) = sigma_model(g) + rho g/6 - rho A/3 lies in (0, 2A) (i.e. tau > 1/2) and
is unique, since h increases. It exists iff rho A/3 > tau_y: rho A/3 is the stress the cell
would carry at tau -> infinity, so rho A <= 3 tau_y means "unyielded" (tau = +inf unclipped).

* Newtonian/Bingham (+ LES), closed form. With y = 3 tau_y / (rho A) and tau0 = 1/2 + 3 nu_p,
  e tau^2 - (tau0/3) tau - cs^2 A = 0 with e = (1 - y)/3 gives

      tau = (tau0 + sqrt(tau0^2 + 12 (1 - y) cs^2 A)) / (2 (1 - y))
      Bingham, cs = 0:  tau = (1/2 + 3 nu_p) / (1 - 3 tau_y / (rho A))
      Newtonian + LES:  tau = (tau0 + sqrt(tau0^2 + 18 sqrt2 cs^2 |P| / rho)) / 2   (Hou et al. 1996)

* Herschel-Bulkley and power law (+ LES): Newton's method on h in the variable z = g^m,
  m = min(n, 1): for n >= 1, h(z) = tau_y + K z^n + rho cs^2 z^2 + rho z/6 - rho A/3; for n < 1,
  h(z) = tau_y + K z + rho cs^2 z^(2/n) + rho z^(1/n)/6 - rho A/3. In both cases h is convex
  and increasing in z with h(0) < 0 (yielded), so Newton converges from ANY z0 > 0: from the
  right of the root monotonically, from the left it overshoots once to the right and then
  decreases monotonically; iterates stay positive; quadratic near the root. The start is the
  previous step's tau (z0 = (A/tau_prev)^m), so in a slowly varying flow one or two iterations
  already reach round-off. One power per iteration: for a general flow index the loop stops
  when the relative step is below NEWTON_TOL = 1e-10 (typically after 2 in a running flow; at
  most NEWTON_ITERATIONS_MAX = 12); for n in {1/3, 1/2, 1, 3/2, 2} the power is a product or a
  sqrt (newton_modes), NEWTON_ITERATIONS = 8 iterations run branch-free and the kernel loop
  vectorises. Measured (Python model of the loop, 300 random cells, tau* in [0.55, 3], start
  10x off either side), worst relative error after 6 / 8 / 10 iterations: n = 0.2: 2e-3 /
  3e-10 / 2e-15; n = 0.3: 2e-5 / 7e-16; n = 0.5: 7e-11 / 7e-16; n = 1.5: 3e-14 / 4e-16;
  n = 2: 1e-5 / 4e-16; n = 3: 0.37 / 1e-3 / 6e-13. From a start 1% off: round-off for all
  (the early exit stops at ~NEWTON_TOL).
  A cold start that is not converged within the bound keeps converging over the next steps,
  since tau_prev carries the estimate.
  tau is evaluated from the model at the last iterate, tau = 1/2 + 3 (sigma_model(g)/(rho g)),
  with the limits g -> 0 taken exactly: tau -> inf (n < 1 or tau_y > 0), 1/2 (n > 1), tau(K).

Clipping: tau_min, tau_max
--------------------------
The unclipped tau is clipped to [tau_min, tau_max] (scene defaults 0.505 and 5.0):
* tau_max bounds the apparent viscosity of unyielded (Bingham/HB plug) and near-zero-shear
  (power law n < 1) regions: those are resolved as a very viscous fluid, nu_max = (tau_max -
  1/2)/3 = 1.5 by default. The regularisation error in a plug of half-width y0 is a velocity
  excess of about (nu_p / nu_max) (y0 / (h - y0))^2 of the plug velocity, and the yield surface
  moves by about y0 nu_p / (nu_max - nu_p); raise tau_max for accuracy (TRT with Lambda = 3/16
  stays stable and keeps the wall half-way at large tau), lower it for robustness.
* tau_min keeps TRT/BGK stable: tau -> 1/2 is a vanishing viscosity (omega -> 2, the ghost
  modes are barely damped); 0.505 leaves a margin for BGK (units.BGK_TAU_MIN = 0.501) and for
  shear-thickening / high-shear regions.
The kernels count clipped cells per thread chunk; the caller reports the fraction.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from parlbm.lattice import C, Q

NEWTONIAN, BINGHAM, HERSCHEL_BULKLEY, POWER_LAW = 0, 1, 2, 3
MODEL_IDS = {"newtonian": NEWTONIAN, "bingham": BINGHAM, "herschel_bulkley": HERSCHEL_BULKLEY,
             "power_law": POWER_LAW}

# Layout of the float64 `params` array passed to the kernels and to local_tau.
P_TAU_MIN, P_TAU_MAX, P_MAGIC, P_TAU0, P_TAU_Y, P_K, P_N, P_CS2 = range(8)
NPARAMS = 8

NEWTON_ITERATIONS = 8  # fixed count of the branch-free (special flow index) path
NEWTON_ITERATIONS_MAX = 12  # bound of the early-exit path (general flow index)
A_OF_PNORM = 3.0 / math.sqrt(2.0)  # gamma_dot * tau = A = A_OF_PNORM * |P| / rho


# -- model functions (inlined into the generated kernels) ----------------------------------

@numba.njit(inline="always", error_model="numpy", cache=True)
def tau_closed(A, rho, tau0, tau_y, cs2):
    """Unclipped tau of a Bingham (tau_y > 0) or Newtonian (tau_y = 0) fluid, optional
    Smagorinsky cs2 = cs^2. +inf where unyielded (rho A <= 3 tau_y). With tau_y = cs2 = 0 the
    result is tau0 bit for bit."""
    rA = rho * A
    d = rA - 3.0 * tau_y
    if d > 0.0:
        r = rA / d  # 1 / (1 - 3 tau_y / (rho A)); exactly 1.0 when tau_y = 0
        return 0.5 * r * (tau0 + math.sqrt(tau0 * tau0 + 12.0 * cs2 * A / r))
    if tau_y > 0.0:
        return math.inf
    return tau0  # A = 0, tau_y = 0: no strain, no eddy viscosity


# Exponent modes of the Newton iteration's one power per step (chosen by the code generator
# from the flow index, so common indices need no pow() call and the kernel loop vectorises):
POW_GENERAL, POW_ONE, POW_SQUARE, POW_SQRT, POW_ZERO = 0, 1, 2, 3, 4
NEWTON_TOL = 1e-10  # relative Newton step below which the general-exponent path stops early


def pow_mode(e: float) -> int:
    """Mode of x**e: POW_ZERO (e = 0), POW_SQRT (1/2), POW_ONE (1), POW_SQUARE (2) or POW_GENERAL."""
    for mode, v in ((POW_ZERO, 0.0), (POW_SQRT, 0.5), (POW_ONE, 1.0), (POW_SQUARE, 2.0)):
        if abs(e - v) < 1e-12:
            return mode
    return POW_GENERAL


def newton_modes(n: float) -> tuple[int, int]:
    """(mode of the per-iteration power, mode of the initial power) for flow index n."""
    if n >= 1.0:
        return pow_mode(n - 1.0), POW_ONE
    return pow_mode(1.0 / n - 1.0), pow_mode(n)


@numba.njit(inline="always", error_model="numpy", cache=True)
def _pw(x, e, mode):
    if mode == POW_ONE:
        return x
    if mode == POW_SQUARE:
        return x * x
    if mode == POW_SQRT:
        return math.sqrt(x)
    if mode == POW_ZERO:
        return 1.0
    return x ** e


@numba.njit(inline="always", error_model="numpy", cache=True)
def tau_newton(A, rho, tau_prev, tau_y, K, n, cs2, emode, imode):
    """Unclipped tau of a Herschel-Bulkley (tau_y > 0) or power-law (tau_y = 0) fluid,
    sigma = tau_y + K g^n (+ rho cs2 g^2), by Newton steps from tau_prev. +inf where unyielded (rho A <= 3 tau_y). emode, imode: newton_modes(n) (pass
    POW_GENERAL for any n). With emode = POW_GENERAL the loop stops once the relative step is
    below NEWTON_TOL (at most NEWTON_ITERATIONS_MAX); the special modes run NEWTON_ITERATIONS
    (branch-free, vectorisable).
    tau is evaluated from the model at the last iterate (no extra power):
    tau = 1/2 + 3 (tau_y / (rho g) + K g^(n-1) / rho + cs2 g)."""
    c = rho * A / 3.0 - tau_y
    a = rho * cs2
    b = rho / 6.0
    g0 = A / tau_prev
    nit = NEWTON_ITERATIONS_MAX if emode == POW_GENERAL else NEWTON_ITERATIONS
    if n >= 1.0:  # variable z = g, convex h(g) = tau_y + K g^n + a g^2 + b g - rho A / 3
        e = n - 1.0
        g = g0
        gn1 = 1.0
        for it in range(nit):
            gn1 = _pw(g, e, emode)  # g^(n-1)
            h = K * g * gn1 + a * g * g + b * g - c
            dh = K * n * gn1 + 2.0 * a * g + b
            dg = h / dh
            if emode == POW_GENERAL and abs(dg) <= NEWTON_TOL * g:
                break
            if it == nit - 1:
                break
            g = max(g - dg, 0.0)
        nu_k = K * gn1  # K g^(n-1)
    else:  # variable z = g^n, g = z^(1/n); convex h(z) = tau_y + K z + a g^2 + b g - rho A / 3
        e = 1.0 / n - 1.0
        z = _pw(g0, n, imode)
        p = 0.0
        g = 0.0
        for it in range(nit):
            p = _pw(z, e, emode)  # z^(1/n - 1) = dg/dz * n
            g = z * p
            h = K * z + a * g * g + b * g - c
            dh = K + (2.0 * a * g + b) * p / n
            dz = h / dh
            if emode == POW_GENERAL and abs(dz) <= NEWTON_TOL * z:
                break
            if it == nit - 1:
                break
            z = max(z - dz, 0.0)
        nu_k = K / p  # K g^(n-1) = K z / g; inf at z = 0 (no shear, n < 1)
    ty_g = tau_y / g if tau_y > 0.0 else 0.0  # no 0/0 for a power law at rest
    tau = 0.5 + 3.0 * ((ty_g + nu_k) / rho + cs2 * g)
    if c <= 0.0 and tau_y > 0.0:
        return math.inf
    return tau


@numba.njit(error_model="numpy", cache=True)
def local_tau(Pneq_norm, rho, tau_prev, model_id, params):
    """Unclipped local relaxation time (lattice units) from |P| = sqrt(P:P), P the
    force-corrected non-equilibrium momentum flux (module docstring), the local density, the
    previous tau of the cell (Newton start; unused by closed forms), the model id and the
    params array (layout P_*). Clip with `clip_tau`. +inf: unyielded."""
    A = A_OF_PNORM * Pneq_norm / rho
    if model_id == NEWTONIAN:
        return tau_closed(A, rho, params[P_TAU0], 0.0, params[P_CS2])
    if model_id == BINGHAM:
        return tau_closed(A, rho, params[P_TAU0], params[P_TAU_Y], params[P_CS2])
    return tau_newton(A, rho, tau_prev, params[P_TAU_Y], params[P_K], params[P_N], params[P_CS2],
                      POW_GENERAL, POW_GENERAL)


@numba.njit(inline="always", cache=True)
def clip_tau(tau_unclipped, tau_min, tau_max):
    """(clipped tau, 1 if it was clipped else 0)."""
    t = min(max(tau_unclipped, tau_min), tau_max)
    return t, 1 if (tau_unclipped < tau_min) | (tau_unclipped > tau_max) else 0


_Cf = C.astype(np.float64)


@numba.njit(error_model="numpy", cache=True)
def pneq_norm(f, Fx, Fy, Fz):
    """(|P|, rho, ux, uy, uz) of one cell's 19 pre-collision populations f (any indexable of
    length 19) with Guo force (Fx, Fy, Fz) (= rho g). For kernels that are not generated."""
    rho = 0.0
    jx = 0.0
    jy = 0.0
    jz = 0.0
    mxx = 0.0
    myy = 0.0
    mzz = 0.0
    mxy = 0.0
    mxz = 0.0
    myz = 0.0
    for q in range(19):
        fq = f[q]
        cx = _Cf[q, 0]
        cy = _Cf[q, 1]
        cz = _Cf[q, 2]
        rho += fq
        jx += fq * cx
        jy += fq * cy
        jz += fq * cz
        mxx += fq * cx * cx
        myy += fq * cy * cy
        mzz += fq * cz * cz
        mxy += fq * cx * cy
        mxz += fq * cx * cz
        myz += fq * cy * cz
    ux = (jx + 0.5 * Fx) / rho
    uy = (jy + 0.5 * Fy) / rho
    uz = (jz + 0.5 * Fz) / rho
    third = rho / 3.0
    pxx = mxx - third - rho * ux * ux + ux * Fx
    pyy = myy - third - rho * uy * uy + uy * Fy
    pzz = mzz - third - rho * uz * uz + uz * Fz
    pxy = mxy - rho * ux * uy + 0.5 * (ux * Fy + uy * Fx)
    pxz = mxz - rho * ux * uz + 0.5 * (ux * Fz + uz * Fx)
    pyz = myz - rho * uy * uz + 0.5 * (uy * Fz + uz * Fy)
    pn = math.sqrt(pxx * pxx + pyy * pyy + pzz * pzz + 2.0 * (pxy * pxy + pxz * pxz + pyz * pyz))
    return pn, rho, ux, uy, uz


@numba.njit(parallel=True, error_model="numpy", cache=True)
def shear_rate(F, base, shape, gx, gy, gz, flag, fluid, tau, out):
    """Shear rate gamma_dot = A / tau (lattice units, 1/step) of each interior cell from the
    populations streamed into it (F copy at `base`, like kernels.boundary.pull_moments) and the
    tau that relaxed them (`tau`: float64 over the ghosted block, flat x-fastest; for a
    Newtonian fluid pass np.full(G, tau)). out: (lx, ly, lz); non-fluid cells get 0."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    G = F.shape[0] // 38  # the copy stride (codegen.layout)
    for k in numba.prange(1, nz - 1):
        f = np.empty(Q)
        for j in range(1, ny - 1):
            for i in range(1, nx - 1):
                n = i + nx * (j + ny * k)
                if flag[i, j, k] != fluid:
                    out[i - 1, j - 1, k - 1] = 0.0
                    continue
                for q in range(Q):
                    f[q] = F[base + q * G + n - (C[q, 0] + nx * (C[q, 1] + ny * C[q, 2]))]
                rho = 0.0
                for q in range(Q):
                    rho += f[q]
                pn, rho, ux, uy, uz = pneq_norm(f, rho * gx, rho * gy, rho * gz)
                out[i - 1, j - 1, k - 1] = A_OF_PNORM * pn / rho / tau[n]


@numba.njit(error_model="numpy", cache=True)
def apparent_viscosity(tau, scale):
    """Apparent dynamic viscosity scale * (tau - 1/2)/3 of a tau array (any shape). With
    scale = density dx^2 / dt it is in Pa s (Rheology.viscosity_si does this)."""
    return scale * (tau - 0.5) / 3.0


# -- the model of a scene ----------------------------------------------------------------

@dataclass(frozen=True)
class Rheology:
    """Rheology of a scene in lattice units.

    model: newtonian | bingham | herschel_bulkley | power_law; tau0: 1/2 + 3 nu for newtonian
    (nu) and bingham (nu_p), the reference tau (units.tau, at shear rate U/H) for the others
    (used only as the initial tau); tau_y: yield stress (lattice: tau_y dt^2 / (rho dx^2));
    K: consistency (lattice: K dt^(2-n) / (rho dx^2)); n: flow index; cs: Smagorinsky constant
    (0: no LES); tau_min, tau_max: clip range; collision: trt | bgk; magic: TRT Lambda.
    density (kg/m^3), dx (m), dt (s): for SI output.
    """

    model: str
    tau0: float
    tau_y: float = 0.0
    K: float = 0.0
    n: float = 1.0
    cs: float = 0.0
    tau_min: float = 0.505
    tau_max: float = 5.0
    collision: str = "trt"
    magic: float = 3.0 / 16.0
    density: float = 1.0
    dx: float = 1.0
    dt: float = 1.0

    @classmethod
    def from_scene(cls, fluid, units) -> "Rheology | None":
        """Rheology of scene.fluid with units (LatticeParams); None for a Newtonian fluid
        without LES (the constant-tau kernel is used then)."""
        les = getattr(fluid, "les", None)
        cs = float(les.cs) if les is not None else 0.0
        if les is not None and les.model != "smagorinsky":
            raise ValueError(f"unknown LES model {les.model!r}")
        if fluid.rheology == "newtonian" and les is None:
            return None
        rho, dx, dt = units.density, units.dx, units.dt
        stress = dt**2 / (rho * dx**2)  # Pa -> lattice
        kw = dict(model=fluid.rheology, tau0=float(units.tau), cs=cs, tau_min=float(fluid.tau_min),
                  tau_max=float(fluid.tau_max), collision=fluid.collision, magic=float(fluid.trt_magic),
                  density=float(rho), dx=float(dx), dt=float(dt))
        if fluid.rheology == "bingham":
            kw["tau_y"] = fluid.yield_stress * stress
        elif fluid.rheology in ("herschel_bulkley", "power_law"):
            n = float(fluid.flow_index)
            kw["n"] = n
            kw["K"] = fluid.consistency * dt ** (2.0 - n) / (rho * dx**2)
            if fluid.rheology == "herschel_bulkley":
                kw["tau_y"] = fluid.yield_stress * stress
        elif fluid.rheology != "newtonian":
            raise ValueError(f"unknown rheology {fluid.rheology!r}")
        return cls(**kw)

    @property
    def model_id(self) -> int:
        return MODEL_IDS[self.model]

    @property
    def bgk(self) -> bool:
        return self.collision == "bgk"

    @property
    def les(self) -> bool:
        return self.cs > 0.0

    def params(self) -> np.ndarray:
        p = np.zeros(NPARAMS)
        p[P_TAU_MIN], p[P_TAU_MAX], p[P_MAGIC] = self.tau_min, self.tau_max, self.magic
        p[P_TAU0], p[P_TAU_Y], p[P_K], p[P_N], p[P_CS2] = self.tau0, self.tau_y, self.K, self.n, self.cs**2
        return p

    @property
    def tau_initial(self) -> float:
        """Initial tau of every cell: tau0 clipped (Newtonian/Bingham: the high-shear limit)."""
        return min(max(self.tau0, self.tau_min), self.tau_max)

    def allocate_tau(self, G: int) -> np.ndarray:
        """The per-cell tau state over a ghosted block of G cells (float64, flat x-fastest)."""
        return np.full(int(G), self.tau_initial)

    def tau_unclipped(self, Pneq_norm, rho, tau_prev=None):
        """local_tau over numpy arrays (tests, diagnostics)."""
        Pn = np.asarray(Pneq_norm, dtype=np.float64)
        rho = np.broadcast_to(np.asarray(rho, dtype=np.float64), Pn.shape)
        tp = np.broadcast_to(np.asarray(self.tau_initial if tau_prev is None else tau_prev, dtype=np.float64), Pn.shape)
        return _local_tau_array(Pn.ravel(), np.ascontiguousarray(rho).ravel(), np.ascontiguousarray(tp).ravel(),
                                self.model_id, self.params()).reshape(Pn.shape)

    @property
    def viscosity_scale(self) -> float:
        """Pa s per unit of lattice dynamic viscosity: density dx^2 / dt."""
        return self.density * self.dx**2 / self.dt

    def viscosity_si(self, tau, rho=None):
        """Apparent dynamic viscosity (Pa s) of tau (lattice), times the lattice density rho if
        given (the model's stress is rho nu gamma_dot)."""
        mu = apparent_viscosity(np.asarray(tau, dtype=np.float64), self.viscosity_scale)
        return mu if rho is None else mu * rho

    def shear_rate_si(self, F, base, shape, gravity, flag, fluid_value, tau):
        """Shear rate field (1/s) of the interior cells (see `shear_rate`)."""
        nx, ny, nz = (int(s) for s in shape)
        out = np.zeros((nx - 2, ny - 2, nz - 2))
        shear_rate(F, int(base), np.array([nx, ny, nz], dtype=np.int64), *(float(v) for v in gravity), flag,
                   fluid_value, tau, out)
        return out / self.dt


@numba.njit(error_model="numpy", cache=True)
def _local_tau_array(Pn, rho, tau_prev, model_id, params):
    out = np.empty_like(Pn)
    for i in range(Pn.shape[0]):
        out[i] = local_tau(Pn[i], rho[i], tau_prev[i], model_id, params)
    return out


class LocalTau:
    """The rheology / LES phase's state on one rank's block: the per-cell relaxation time (the
    next step's Newton start and the viscosity field), the clipped-cell counts and the
    generated kernels that solve the model inside the stream-collide
    (kernels.codegen_rheology). The fluid calls it where a constant tau would be used
    (parlbm.fluid.ConstantTau has the same methods)."""

    pure = False  # the kernels update the cells' tau and clipped counts: each cell once

    def __init__(self, shape, lay, rheology: Rheology, prefetch: bool):
        """`shape`: the ghosted block; `lay`: its kernel layout (codegen.layout)."""
        from parlbm.kernels.codegen_rheology import rheology_kernels

        self.rheology = rheology
        self.kernels = rheology_kernels(lay, rheology, prefetch)
        self.shape = tuple(int(s) for s in shape)
        self.tau_field = rheology.allocate_tau(int(np.prod(self.shape)))  # stateful: Newton start
        self.params = rheology.params()
        self.clipped = np.zeros(1, dtype=np.int64)  # cells clipped per chunk of runs, last step

    def collide(self, parity, F, run_start, run_len, run_chunk, g, wrap=None):
        from parlbm.fluid import NO_WRAP

        wrap = NO_WRAP if wrap is None else wrap
        chunks = run_chunk.shape[0] - 1
        if self.clipped.shape[0] < chunks:
            self.clipped = np.zeros(chunks, dtype=np.int64)
        self.clipped[:] = 0
        self.kernels[parity](F, run_start, run_len, run_chunk, wrap, self.tau_field, self.clipped, self.params, *g)

    def clipped_cells(self) -> int:
        return int(self.clipped.sum())

    def tau_interior(self, shape):
        return self.tau_field.reshape(self.shape, order="F")[1:-1, 1:-1, 1:-1].copy()
