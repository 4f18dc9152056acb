"""Dam break (Martin & Moyce 1952, n^2 = 2): surge front against the experiment and the
shallow-water (Ritter) bound, from front_position_x in series.csv."""
import csv
import math
import os

import numpy as np
import pytest

from mpirun import REPO, run_cli

SCENE = os.path.join(REPO, "jobs", "scenes", "dam_break.toml")
A = 0.0572  # column width a (m); height 2a

# Martin & Moyce (1952), Phil. Trans. R. Soc. A 244, Fig. 3, n^2 = 2, a = 2.25 in:
# T = t sqrt(2 g / a), Z = x / a (as digitised in the SPH literature).
MM_T = np.array([0.832, 1.219, 1.997, 2.547, 3.345, 4.034, 4.418])
MM_Z = np.array([1.217, 1.474, 2.292, 2.995, 4.134, 4.944, 5.881])


@pytest.fixture(scope="module")
def front(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("dam"))
    run_cli(["run", SCENE, "--out", out, "--quiet", "--set", "time.end=0.24"], ranks=2, timeout=1200)
    with open(os.path.join(out, "series.csv")) as fh:
        rows = list(csv.DictReader(fh))
    t = np.array([float(r["time"]) for r in rows])
    x = np.array([float(r["front_position_x"]) for r in rows])
    m = np.array([float(r["fluid_mass"]) for r in rows])
    return t * math.sqrt(2 * 9.81 / A), x / A, m


def test_front_follows_martin_moyce(front):
    T, Z, _ = front
    model = np.interp(MM_T, T, Z)
    err = np.abs(model / MM_Z - 1)
    print("T", MM_T, "Z model", np.round(model, 3), "experiment", MM_Z, "relative error", np.round(err, 3))
    # measured at dx = 2 mm (2 ranks): mean 4.9%, max 9.9% (the model runs slightly ahead);
    # asserted about 1.2-1.3x that
    assert err.max() < 0.12
    assert err.mean() < 0.063


def test_front_below_ritter_bound(front):
    T, Z, m = front
    ritter = 1 + 2 * T  # x = a + 2 sqrt(g 2a) t (dry bed, frictionless)
    assert np.all(Z <= ritter + 0.05)
    assert np.abs(m / m[0] - 1).max() < 1e-12
