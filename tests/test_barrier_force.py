"""Barrier force of the main job's scene without grains (jobs/scenes/debris_flow_barrier.toml,
the whole [particles] section cut) against the hydrostatic + dynamic design estimate

    F = (k rho g_n h^2 / 2 + alpha rho v^2 h) w,

h and v measured upstream in the run, g_n = 9.476 m/s^2 the floor-normal gravity of the 15
degree channel, w = 0.1 m the channel width, rho = 1800 kg/m^3.

Model and coefficients
  * static part, k = 1: the hydrostatic thrust of mud at rest on the wall; with the depth h at
    the wall above the barrier height H (the deposit overtops the barrier) the pressure acts on
    the wall's height only: rho g_n w (h H - H^2 / 2). Armanini 1997, "On the dynamic impact of
    debris flows", in Recent developments on debris flows, Lecture Notes in Earth Sciences 64,
    Springer, 208-226, splits the force into this hydrostatic thrust and a dynamic part. (The
    "hydrostatic" design models compiled by Hübl et al. 2009, "Debris flow impact
    estimation", Proc. 11th Int. Symp. on Water Management and Hydraulic Engineering, Ohrid,
    take k > 1 as an impact factor that stands for the dynamic part; here that part is
    separate, so k = 1.)
  * dynamic part, alpha rho v^2 h w: alpha = 1 is the momentum flux of the incoming flow
    (Armanini 1997); the hydrodynamic coefficients compiled by Hübl et al. 2009 from flume and
    field data run from about 1 to 5 (larger for grain-laden, surging flows). Here, with the
    peak force and the flow at first contact, the run implies alpha = 1.4 (below).

What is measured (one rank, dx = 6.25 mm: 128 x 16 x 32 cells, the barrier 13 cells = 81.25 mm
high as the cell-centre voxelisation of the 80 mm box gives; time.end = 0.75 s)
  * force: obstacle.barrier.force_x every 10 steps, which is the mean of that step's and the
    last step's momentum exchange (parlbm.phases.FluidPhase.obstacle_forces): one step's value
    alternates between even and odd steps (at t = 0.65-0.7 s: 11.9 N on even, 7.3 N on odd
    steps, each +-0.7 N; at dx = 5 mm 9.5 N on even, 9.9 N on odd steps), so a sample at a
    fixed even stride would be 24% off; the pair mean agrees with the integral of the pressure
    field over the wall face (9.5-10.3 N against 9.4-10.1 N). What is left rings with the
    pressure waves of the weakly compressible fluid (+-10%), so the force is averaged over
    0.1 s windows.
  * depth profile h(x) = the fill summed over each column times dx, averaged across the width;
    depth-averaged velocity v(x) = sum(fill u_x) dx / h; every 0.01 s.
  * static phase, t = 0.65-0.75 s (the front reached the barrier at 0.35 s; the mud behind the
    wall has nearly stopped, v < 0.5 m/s one barrier height upstream): mean force 9.63 N
    against the hydrostatic estimate 9.65 N from the depth at the wall (the three columns just
    upstream of its face, 0.110 m > H, so the overtopping formula), -0.2%. Asserted within 6%.
    The mud overtopping the crest leaves the wall as a nappe: the lee face stays dry (no thrust
    against the flow), the sheet lands 1-2 cm downstream. dx = 5 mm (the scene's own): 9.62 N
    against 9.57 N, +0.5%; dx = 10 mm: 9.00 N against 8.33 N, +8% (too coarse).
  * impact phase: the 0.1 s window around the peak of the force (centred at 0.50 s) averages
    11.00 N, only 14% above the static force: the surge is slow. The incoming flow two barrier
    heights upstream (x = 0.49 m), averaged over the 0.05 s after first contact (before the
    surge reflected by the wall gets there), has h = 34.6 mm and v = 1.06 m/s (Froude 1.85).
    With k = 1 and alpha = 1 the estimate is 7.98 N: the run is 38% above it. The alpha the run
    implies, (F - rho g_n h^2 w / 2) / (rho v^2 h w), is 1.43, inside the published 1-5 near its
    lower end; asserted 1.2 < alpha < 1.7. dx = 5 mm: 11.08 N, h = 34.3 mm, v = 1.07 m/s,
    alpha 1.43; dx = 10 mm: alpha 1.39. The implied alpha depends on where the incoming flow is
    measured, because the surge deepens behind its front: 2.1 at one barrier height upstream,
    1.7 at 1.5 H, 1.25 at 3 H (0.05-0.15 s force windows change it by 0.05). The peak is the
    run-up of the surge on the wall: the depth at the wall reaches 0.128 m (1.6 H) at 0.5 s and
    settles to 0.110 m.

Reproduce the figures (printed):
    NUMBA_NUM_THREADS=1 .venv/bin/python -m pytest -s -q tests/test_barrier_force.py
(dx = 5 or 10 mm: edit DX.) Run time on one core: 13 s with the numba kernels cached, about
40 s with a cold cache (the block shape's kernels compile once).
"""
import math
import os

import numpy as np
import pytest

from mpirun import REPO

SCENE = os.path.join(REPO, "jobs", "scenes", "debris_flow_barrier.toml")
DX = 0.00625
T_END = 0.75
RHO, GN, W = 1800.0, 9.476, 0.1
X_BARRIER, H_NOMINAL = 0.65, 0.08
FORCE_EVERY = 10  # steps between force samples
FIELD_EVERY = 0.01  # s between depth-profile samples
STATIC = (0.65, 0.75)  # s: the static phase's averaging window
WINDOW = 0.1  # s: averaging window of the force around its peak
INFLOW_AFTER = 0.05  # s: the incoming flow is averaged over this long after first contact


def fluid_only_scene(tmp_path):
    text = open(SCENE).read()
    text = text[:text.index("[particles]")] + text[text.index("[output]"):]
    path = os.path.join(tmp_path, "debris_flow_barrier_fluid.toml")
    with open(path, "w") as fh:
        fh.write(text)
    return path


def hydrostatic(h, H):
    """Thrust (N) of still liquid of depth h on a wall of height H across the channel."""
    return RHO * GN * W * (h * H - H * H / 2 if h > H else h * h / 2)


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    from mpi4py import MPI

    from parlbm.runner import Run
    from parlbm.scene import load_scene

    path = fluid_only_scene(str(tmp_path_factory.mktemp("barrier")))
    sets = [f"domain.dx={DX}", f"time.end={T_END}", "output.report=false"]
    run = Run(load_scene(path, sets), MPI.COMM_SELF, None, progress=False)
    dx, dt = run.units.dx, run.units.dt
    assert math.isclose(dx, DX)
    field_every = max(1, int(round(FIELD_EVERY / dt / FORCE_EVERY)))
    ft, ht, hs, qs = [], [], [], []
    n = 0
    while run.sim.time < T_END - 0.5 * dt:
        run.run(FORCE_EVERY)
        n += 1
        # the series value: the mean of this step's and the last step's (one step's alternates)
        ft.append((run.sim.time - dt / 2, run.diagnostics()["obstacle.barrier.force_x"]))
        if n % field_every == 0:
            f = run.fields(("fill", "velocity"))
            fill, u = f["fill"], f["velocity"][..., 0]
            ht.append(run.sim.time)
            hs.append(fill.sum(axis=2).mean(axis=1) * dx)
            qs.append((fill * u).sum(axis=2).mean(axis=1) * dx)
    ft = np.array(ft)
    return {"dx": dx, "t": ft[:, 0], "F": ft[:, 1], "th": np.array(ht), "h": np.array(hs),
            "q": np.array(qs), "H": math.floor(H_NOMINAL / dx + 0.5) * dx}


def test_static_force_is_hydrostatic(record):
    r = record
    dx, th = r["dx"], r["th"]
    ib = int(round(X_BARRIER / dx))  # first barrier cell; the wall face is at ib dx
    sel = (r["t"] > STATIC[0]) & (r["t"] <= STATIC[1])
    F = r["F"][sel].mean()
    selh = (th > STATIC[0]) & (th <= STATIC[1])
    hb = r["h"][selh, ib - 3:ib].mean(axis=1)  # depth at the wall: the three columns upstream
    est = np.mean([hydrostatic(h, r["H"]) for h in hb])
    vH = r["q"][selh, ib - int(round(r["H"] / dx))] / r["h"][selh, ib - int(round(r["H"] / dx))]
    print(f"\nstatic phase {STATIC[0]}-{STATIC[1]} s: force {F:.3f} N, depth at the wall "
          f"{hb.mean():.4f} m (barrier {r['H']:.5f} m), hydrostatic estimate {est:.3f} N, "
          f"error {F / est - 1:+.3f}; v one barrier height upstream {vH.max():.3f} m/s at most")
    assert hb.min() > r["H"]  # the deposit overtops the barrier: the overtopping formula applies
    assert vH.max() < 0.6  # nearly still behind the wall
    # measured -0.2% at dx = 6.25 mm (+0.5% at 5 mm, +8% at 10 mm)
    assert abs(F / est - 1) < 0.06


def test_impact_force_implies_published_alpha(record):
    r = record
    dx, t, Fs, th = r["dx"], r["t"], r["F"], r["th"]
    # peak of the force, smoothed over the averaging window
    m = max(1, int(round(WINDOW / (t[1] - t[0]))))
    smooth = np.convolve(Fs, np.ones(m) / m, mode="same")
    smooth[: m // 2] = smooth[-(m // 2):] = 0.0
    tp = t[np.argmax(smooth)]
    F = Fs[np.abs(t - tp) <= WINDOW / 2].mean()
    # the incoming flow, two barrier heights upstream, just after first contact
    t0 = t[np.argmax(Fs > 1.0)]
    iu = int(round((X_BARRIER - 2 * H_NOMINAL) / dx))
    sel = (th >= t0) & (th <= t0 + INFLOW_AFTER)
    h = r["h"][sel, iu].mean()
    v = (r["q"][sel, iu] / r["h"][sel, iu]).mean()
    static = RHO * GN * W * h * h / 2  # k = 1
    dynamic = RHO * v * v * h * W  # alpha = 1
    alpha = (F - static) / dynamic
    ib = int(round(X_BARRIER / dx))
    runup = r["h"][:, ib - 3:ib].mean(axis=1).max()
    print(f"\nimpact: first contact {t0:.3f} s, peak window centred at {tp:.3f} s: force {F:.3f} N; "
          f"upstream (x = {(iu + 0.5) * dx:.4f} m) h {h:.4f} m, v {v:.3f} m/s, "
          f"Froude {v / math.sqrt(GN * h):.2f}; estimate k = alpha = 1: {static + dynamic:.3f} N "
          f"(run {F / (static + dynamic) - 1:+.3f}); implied alpha {alpha:.3f}; run-up at the wall "
          f"{runup:.4f} m")
    assert 0.3 < t0 < 0.4  # the front reaches the barrier near 0.34 s
    assert 0.02 < h < 0.05 and 0.8 < v < 1.3  # a supercritical surge
    assert F / (static + dynamic) > 1.2  # alpha = 1 (the momentum flux alone) underestimates
    # measured alpha 1.43 at dx = 6.25 mm (1.43 at 5 mm, 1.39 at 10 mm): in the published 1-5,
    # bracketed tightly
    assert 1.2 < alpha < 1.7
