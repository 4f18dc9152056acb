"""Slump of a Bingham sample (spreading limit): final radius against
tau_y = 225 rho g Omega^2 / (128 pi^2 R^5) and profile against h(r) = sqrt(2 tau_y (R - r)/(rho g)).
Slow: 13500 steps of a 125 x 125 x 30 quarter domain per yield stress, and a planar slump."""
import glob
import math
import os

import h5py
import numpy as np
import pytest

from mpirun import REPO, run_cli

SCENE = os.path.join(REPO, "jobs", "scenes", "slump.toml")
RHO, G = 1000.0, 9.81


def final_shape(out):
    path = sorted(glob.glob(os.path.join(out, "snapshots", "*.h5")))[-1]
    with h5py.File(path, "r") as f:
        fill = f["fields/fill"][()]
        dx = float(f.attrs["dx"])
    omega = 4 * fill.sum() * dx**3  # a quarter is simulated
    h = fill.sum(axis=2) * dx
    R = math.sqrt(4 * (fill[:, :, 0] >= 0.5).sum() * dx * dx / math.pi)  # footprint radius
    x = (np.arange(h.shape[0]) + 0.5) * dx
    r = np.sqrt(x[:, None] ** 2 + x[None, :] ** 2)
    return omega, R, h, r


def band_errors(h, r, R, tau_y, hf=0.0):
    """Relative error of the mean height in bands of 0.1 R from 0.3 R to 0.8 R (away from the
    centre and the edge) against h = sqrt(hf^2 + 2 tau_y (R - r) / (rho g)); r: the radius
    (or the distance from the symmetry plane) of each entry of h."""
    errs = []
    for lo in (0.3, 0.4, 0.5, 0.6, 0.7):
        band = (r >= lo * R) & (r < (lo + 0.1) * R)
        errs.append(h[band].mean() / math.sqrt(hf**2 + 2 * tau_y * (R - r[band].mean()) / (RHO * G)) - 1)
    return np.array(errs)


def front_step(tau_y):
    """Height a plastic front can stand at: the critical height of a vertical cut in a cohesive
    (Tresca) material, 3.83 c / (rho g) with c = tau_y (Taylor 1948)."""
    return 3.83 * tau_y / (RHO * G)


# Measured errors (2 ranks, dx = 1 mm, at rest) and the tolerances asserted, about 1.3x them:
# (final R, mean and largest profile band error, the same with the front step). Both ends of
# the range run: 7.5 Pa in `make test`, 5 Pa (the larger errors) in `make test-slow`.
CYLINDER = {  # tau_y: measured R -4.9%; bands (+2, +4, +6, +10, +14%), with the step within 2.4%
    7.5: {"R": 0.064, "mean": 0.093, "max": 0.18, "step_mean": 0.02, "step_max": 0.032},
    # measured R -4.9%; bands (-2, +2, +6, +11, +17%), with the step within 8.8% (mean 4.2%)
    5.0: {"R": 0.064, "mean": 0.095, "max": 0.22, "step_mean": 0.055, "step_max": 0.115},
}


@pytest.mark.parametrize("tau_y", [pytest.param(5.0, marks=pytest.mark.slow), 7.5])
def test_slump_spreading_limit(tmp_path, tau_y):
    tol = CYLINDER[tau_y]
    out = str(tmp_path)
    run_cli(["run", SCENE, "--out", out, "--quiet", "--set", f"fluid.yield_stress={tau_y}"], ranks=2, timeout=3000)
    omega, R, h, r = final_shape(out)
    R_theory = (225 * RHO * G * omega**2 / (128 * math.pi**2 * tau_y)) ** 0.2
    print(f"tau_y = {tau_y} Pa: R = {R * 1e3:.1f} mm, theory {R_theory * 1e3:.1f} mm")
    assert abs(R / R_theory - 1) < tol["R"]
    errs = band_errors(h, r, R, tau_y)
    print("profile errors", np.round(errs, 3))
    # Beyond 0.6 R the law holds locally (h^2 + 2 tau_y r/(rho g) constant) but for an R 7%
    # beyond the footprint: the front stands as a step about 4 tau_y/(rho g) high (the same at
    # dx = 0.78 mm), which the thin-layer limit leaves out (README, "Slump").
    assert np.abs(errs).mean() < tol["mean"] and np.abs(errs).max() < tol["max"]
    # With the front standing as a plastic step (front_step: 3.83 tau_y / (rho g)) the rest
    # follows h^2 = h_f^2 + 2 tau_y (R - r) / (rho g), with no fitted parameter.
    errs_step = band_errors(h, r, R, tau_y, front_step(tau_y))
    print("profile errors with the front step", np.round(errs_step, 3))
    assert np.abs(errs_step).mean() < tol["step_mean"] and np.abs(errs_step).max() < tol["step_max"]


PLANAR = os.path.join(REPO, "tests", "scenes", "slump_planar.toml")


# Measured (2 ranks, dx = 1 mm, 10 s) and asserted, about 1.3x: (final L, mean and largest
# profile band error, mean with the front step). 5 Pa runs in `make test`, 2.5 Pa in `make test-slow`.
PLANAR_TOL = {
    # measured L +0.0%; bands -2.2, 0.0, +2.2, +3.8, +6.6% (mean 3.0%); with the step mean 1.8%
    # (docs/plots/slump_profile.py prints them)
    5.0: {"L": 0.012, "mean": 0.039, "max": 0.086, "step_mean": 0.024},
    # measured L -3.7%; bands +3, +4, +5, +7, +10% (mean 5.6%); with the step mean 4.0%
    2.5: {"L": 0.048, "mean": 0.073, "max": 0.13, "step_mean": 0.052},
}


@pytest.mark.parametrize("tau_y, block", [pytest.param(2.5, "[0.08, 0.004, 0.012]", marks=pytest.mark.slow),
                                          (5.0, "[0.06, 0.004, 0.016]")])
def test_planar_slump_reaches_the_spreading_limit(tmp_path, tau_y, block):
    """Planar slump, 10 s on 2 ranks: final length L = (3 A / (2 sqrt(2 tau_y / (rho g))))^(2/3)
    and h(x) = sqrt(2 tau_y (L - x) / (rho g)) by bands of 0.1 L from 0.3 L to 0.8 L, within
    the tolerances of PLANAR_TOL. Both blocks are taller than the final centre height, so
    the whole sample yields on its way (the theory's assumption). It comes to the limit from
    below and stays there since the gas pressure acts at the surface itself
    (kernels.boundary.gas_link_density). Before, the surface set into one-cell steps and the
    sample crept on through the limit (plastic viscosity 0.25 Pa s: L +7% at 24 s, moving).
    The sample is periodic in y (4 cells): the interface cells' relaxation time averages
    their neighbours' across that axis (FreeSurface.h_tau)."""
    tol = PLANAR_TOL[tau_y]
    out = str(tmp_path)
    run_cli(["run", PLANAR, "--out", out, "--quiet", "--set", f"fluid.yield_stress={tau_y}",
             "--set", f"fluid.fill[0].max={block}"], ranks=2, timeout=3000)
    path = sorted(glob.glob(os.path.join(out, "snapshots", "*.h5")))[-1]
    with h5py.File(path, "r") as f:
        fill = f["fields/fill"][()]
        dx = float(f.attrs["dx"])
    h = fill.sum(axis=2).mean(axis=1) * dx
    area = h.sum() * dx
    L = (fill[:, :, 0] >= 0.5).sum() / fill.shape[1] * dx  # footprint
    L_theory = (3 * area / (2 * math.sqrt(2 * tau_y / (RHO * G)))) ** (2 / 3)
    x = (np.arange(h.size) + 0.5) * dx
    errs = band_errors(h, x, L, tau_y)
    print(f"tau_y = {tau_y} Pa: L = {L * 1e3:.1f} mm, theory {L_theory * 1e3:.1f} mm; profile errors", np.round(errs, 3))
    assert abs(L / L_theory - 1) < tol["L"]
    assert np.abs(errs).mean() < tol["mean"] and np.abs(errs).max() < tol["max"]
    errs_step = band_errors(h, x, L, tau_y, front_step(tau_y))
    print("profile errors with the front step", np.round(errs_step, 3))
    assert np.abs(errs_step).mean() < tol["step_mean"]
