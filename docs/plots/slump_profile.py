"""Final height profile of a Bingham slump against the spreading limit, as a PNG.

    python docs/plots/slump_profile.py DIR [--planar] [--out FILE.png]

DIR is the output folder of a slump run, e.g. (the 5 Pa planar block of tests/test_slump.py,
about 4 minutes on 2 ranks of a 2-core machine):

    mpiexec -n 2 .venv/bin/python -m parlbm run tests/scenes/slump_planar.toml --out DIR \\
        --set fluid.yield_stress=5.0 --set "fluid.fill[0].max=[0.06, 0.004, 0.016]"

or `jobs/scenes/slump.toml` (a quarter cylinder) without --planar. The height h is the
liquid fraction summed over z in the last snapshot; it is drawn against the thin-layer limit
h = sqrt(2 tau_y (R - x) / (rho g)) (Roussel & Coussot 2005), R the footprint's length or
radius, and against the same law with the front standing as a plastic step of 3.83 tau_y /
(rho g) (Taylor 1948). Prints the band errors that tests/test_slump.py asserts.
"""
import argparse
import glob
import json
import math
import os

import h5py
import numpy as np

G = 9.81


def profile(out, planar):
    """(x or r of each column, its height h, footprint length or radius R, tau_y, rho)."""
    with open(os.path.join(out, "run.json")) as fh:
        fluid = json.load(fh)["scene"]["fluid"]
    path = sorted(glob.glob(os.path.join(out, "snapshots", "*.h5")))[-1]
    with h5py.File(path, "r") as f:
        fill = f["fields/fill"][()]
        dx = float(f.attrs["dx"])
    x = (np.arange(fill.shape[0]) + 0.5) * dx
    if planar:
        h = fill.sum(axis=2).mean(axis=1) * dx
        R = (fill[:, :, 0] >= 0.5).sum() / fill.shape[1] * dx
        return x, h, R, float(fluid["yield_stress"]), float(fluid["density"])
    h = fill.sum(axis=2) * dx  # a quarter cylinder: the axis at the origin corner
    R = math.sqrt(4 * (fill[:, :, 0] >= 0.5).sum() * dx * dx / math.pi)
    r = np.sqrt(x[:, None] ** 2 + x[None, :] ** 2)
    return r.ravel(), h.ravel(), R, float(fluid["yield_stress"]), float(fluid["density"])


def law(r, R, tau_y, rho, hf=0.0):
    return np.sqrt(hf ** 2 + 2 * tau_y * np.clip(R - r, 0.0, None) / (rho * G))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir")
    ap.add_argument("--planar", action="store_true", help="a planar block (default: a quarter cylinder)")
    ap.add_argument("--out", default=None, help="PNG file (default: DIR/slump_profile.png)")
    args = ap.parse_args(argv)
    r, h, R, tau_y, rho = profile(args.dir, args.planar)
    hf = 3.83 * tau_y / (rho * G)
    for name, step in (("thin-layer limit", 0.0), ("with the front step", hf)):
        errs = []
        for lo in (0.3, 0.4, 0.5, 0.6, 0.7):
            band = (r >= lo * R) & (r < (lo + 0.1) * R)
            errs.append(h[band].mean() / law(r[band].mean(), R, tau_y, rho, step) - 1)
        print(f"{name}: band errors (0.3-0.8 R)", np.round(errs, 3), f"mean {np.abs(errs).mean():.1%}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    keep = h > 0
    ax.plot(r[keep] * 1e3, h[keep] * 1e3, "." if not args.planar else "o-", ms=2 if not args.planar else 3,
            label="parlbm, at rest")
    s = np.linspace(0.0, R, 200)
    ax.plot(s * 1e3, law(s, R, tau_y, rho) * 1e3, "-", label="thin-layer limit (Roussel & Coussot 2005)")
    ax.plot(s * 1e3, law(s, R, tau_y, rho, hf) * 1e3, "--", label="the same with the front step (3.83 tau_y / rho g)")
    ax.axvspan(0.3 * R * 1e3, 0.8 * R * 1e3, color="0.9", zorder=0, label="bands the test checks")
    ax.set_xlabel("x (mm)" if args.planar else "r (mm)")
    ax.set_ylabel("h (mm)")
    ax.set_title(f"{'planar' if args.planar else 'cylindrical'} Bingham slump, tau_y = {tau_y:g} Pa")
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = args.out or os.path.join(args.dir, "slump_profile.png")
    fig.savefig(out, dpi=120)
    print("wrote", out)


if __name__ == "__main__":
    main()
