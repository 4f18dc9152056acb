"""Surge front of a dam-break run against Martin & Moyce (1952), as a PNG.

    python docs/plots/dambreak_front.py DIR [--out FILE.png]

DIR is the output folder of `python -m parlbm run jobs/scenes/dam_break.toml --out DIR`; the
front is series.csv's front_position_x. Z = x / a against T = t sqrt(2 g / a), a = 57.2 mm.
Prints the relative error at each experimental point (what tests/test_dambreak.py asserts).
"""
import argparse
import csv
import math
import os

import numpy as np

A, G = 0.0572, 9.81
# J. C. Martin and W. J. Moyce (1952), Phil. Trans. R. Soc. A 244, Fig. 3, n^2 = 2 (as in tests/test_dambreak.py)
MM_T = np.array([0.832, 1.219, 1.997, 2.547, 3.345, 4.034, 4.418])
MM_Z = np.array([1.217, 1.474, 2.292, 2.995, 4.134, 4.944, 5.881])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir")
    ap.add_argument("--out", default=None, help="PNG file (default: DIR/dambreak_front.png)")
    args = ap.parse_args(argv)
    with open(os.path.join(args.dir, "series.csv")) as fh:
        rows = list(csv.DictReader(fh))
    T = np.array([float(r["time"]) for r in rows]) * math.sqrt(2 * G / A)
    Z = np.array([float(r["front_position_x"]) for r in rows]) / A
    inside = MM_T <= T.max()
    err = np.interp(MM_T[inside], T, Z) / MM_Z[inside] - 1
    print("T", MM_T[inside], "relative error", np.round(err, 3),
          f"mean {np.abs(err).mean():.1%}, max {np.abs(err).max():.1%}" if inside.any() else "")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(T, Z, "-", label="parlbm")
    ax.plot(MM_T, MM_Z, "o", label="Martin & Moyce (1952), n^2 = 2")
    ax.plot(T, 1 + 2 * T, ":", label="Ritter (frictionless)")
    ax.set_xlabel("T = t sqrt(2 g / a)")
    ax.set_ylabel("Z = x / a")
    ax.set_ylim(0, max(6.5, float(Z.max()) * 1.1))
    ax.legend()
    fig.tight_layout()
    out = args.out or os.path.join(args.dir, "dambreak_front.png")
    fig.savefig(out, dpi=120)
    print("wrote", out)


if __name__ == "__main__":
    main()
