"""Drag on a simple cubic array of spheres against Zick & Homsy (1982), as a PNG.

    python docs/plots/drag_zick_homsy.py [--out FILE.png]

Runs the fixed-sphere drag of tests/test_coupling.py (spheres of about 16 cells centred on a
cell, TRT tau = 1, a body force on the fluid) at c = 0.027, 0.064, 0.125, 0.216 and 0.343
(about two minutes on one core) and plots K / (1 - c) with the references: Zick & Homsy's
table and the Hasimoto / Sangani & Acrivos series. Prints the relative errors (what
test_drag_simple_cubic_array_four_fractions asserts).
"""
import argparse
import math
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(HERE)), "tests"))

CASES = [(0.027, 43), (0.064, 31), (0.125, 25), (0.216, 21), (0.343, 19)]  # (c, box cells)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(HERE, "drag_zick_homsy.png"))
    args = ap.parse_args(argv)
    from test_coupling import ZICK_HOMSY, drag_K, k_series

    cs, ks = [], []
    for c, L in CASES:
        d = L * (6 * c / math.pi) ** (1 / 3)
        _, _, K = drag_K(d, L)
        cs.append(c)
        ks.append(K / (1 - c))
        print(f"c = {c}: d = {d:.2f} cells, K = {ks[-1]:.3f}, Zick & Homsy {ZICK_HOMSY[c]}, "
              f"error {ks[-1] / ZICK_HOMSY[c] - 1:+.1%}", flush=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    c = np.linspace(0.005, 0.36, 200)
    ax.plot(c, k_series(c), "k-", lw=1, label="Hasimoto / Sangani & Acrivos series")
    ax.plot(list(ZICK_HOMSY), list(ZICK_HOMSY.values()), "ks", mfc="none", label="Zick & Homsy (1982)")
    ax.plot(cs, ks, "o", color="C0", label="parlbm, d = 16 cells")
    ax.set_yscale("log")
    ax.set_xlabel("solid fraction c")
    ax.set_ylabel("K = F / (6 pi mu a U)")
    ax.set_title("Drag on a simple cubic array of spheres")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
