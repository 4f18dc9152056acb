"""`python -m parlbm report DIR`: the plots exist and are images, the summary's numbers are the
series.csv values they come from, and plots a run cannot have are left out with a reason."""
import math
import os
import re
import shutil
import struct

import numpy as np
import pytest

from mpirun import REPO, run_cli
from parlbm import report

DAMBREAK = os.path.join(REPO, "tests", "scenes", "dambreak_small.toml")
GRANULAR = os.path.join(REPO, "jobs", "scenes", "granular_tetra_barrier.toml")


@pytest.fixture(scope="module")
def dambreak(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("dambreak"))
    run_cli(["run", DAMBREAK, "--out", out, "--quiet", "--set", "time.end=0.1", "--set", "output.every=0.01",
             "--set", "output.series_every=0.005"])
    return out


@pytest.fixture(scope="module")
def granular(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("granular"))
    run_cli(["run", GRANULAR, "--out", out, "--quiet", "--set", "time.end=0.04", "--set", "output.every=0.01"])
    return out


def png_size(path):
    data = open(path, "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    assert data[12:16] == b"IHDR"
    w, h = struct.unpack(">II", data[16:24])
    return w, h


def summary_value(text, label):
    """The first number after `label` in summary.md."""
    m = re.search(re.escape(label) + r"[^0-9+-]*([-+]?[0-9.]+(?:e[-+]?\d+)?)", text)
    assert m, f"{label!r} not in summary.md"
    return float(m.group(1))


def close(a, b):
    return math.isclose(a, b, rel_tol=1e-5, abs_tol=1e-12)


def check_images(d, names):
    for n in names:
        w, h = png_size(os.path.join(d, n))
        assert 300 <= w <= 2000 and 200 <= h <= 3000, (n, w, h)


def test_dambreak_report(dambreak):
    p = run_cli(["report", dambreak])
    rd = os.path.join(dambreak, "report")
    assert f"wrote {rd}/summary.md" in p.stdout
    check_images(rd, ["obstacle_forces.png", "front.png", "flow_depth.png", "side_view.png"])
    text = open(os.path.join(rd, "summary.md")).read()
    header, cols = report.read_series(dambreak)
    fx = cols["obstacle.bump.force_x"]
    assert np.abs(fx).max() > 0, "the surge must reach the bump in this run"
    # peak = the column's value of largest magnitude; static = mean of the last 10% of the rows
    row = re.search(r"\| bump \| force_x \| (\S+) \| (\S+) \| (\S+) \| (\S+) \|", text)
    assert row, text
    i = int(np.argmax(np.abs(fx)))
    assert close(float(row.group(1)), fx[i]) and close(float(row.group(2)), cols["time"][i])
    k = max(1, math.ceil(0.1 * len(fx)))
    assert close(float(row.group(3)), fx[-k:].mean()) and close(float(row.group(4)), fx[-1])
    assert close(summary_value(text, "run-out (largest front position):"), np.nanmax(cols["front_position_x"]))
    m = cols["fluid_mass"]
    assert close(summary_value(text, "fluid_mass first:"), m[0])
    assert close(summary_value(text, "last:"), m[-1])
    assert close(summary_value(text, "relative change (last - first) / first:"), (m[-1] - m[0]) / m[0])
    wall = cols["wall_seconds"]
    assert close(summary_value(text, "wall time:"), wall[-1])  # one job segment: the last row's value
    dw = np.diff(wall, prepend=0.0)
    assert close(summary_value(text, "mean MLUPS:"), (cols["mlups"] * dw).sum() / dw.sum())
    assert "ranks: 1" in text
    assert "No grain counts" in text
    # the flow depth upstream of the bump: the column of cells at x = 0.0395 m, every snapshot
    res = report.make_report(dambreak, os.path.join(dambreak, "report2"))
    snaps = report.snapshots(dambreak)
    import h5py

    depths = []
    for _, path in snaps:
        with h5py.File(path, "r") as f:
            depths.append(f["fields"]["fill"][39, :, :].sum(axis=1).mean() * f.attrs["dx"])
    assert close(res["numbers"]["bump.depth_max"], max(depths)) and max(depths) > 0


def test_granular_report(granular):
    p = run_cli(["report", granular])
    rd = os.path.join(granular, "report")
    check_images(rd, ["obstacle_forces.png", "front.png", "side_view.png"])
    assert not os.path.exists(os.path.join(rd, "flow_depth.png"))
    assert "left out flow_depth.png: no snapshot has the fill field" in p.stdout
    text = open(os.path.join(rd, "summary.md")).read()
    assert "- flow_depth.png: no snapshot has the fill field" in text
    assert "No fluid mass" in text and "mean MLUPS: n/a" in text
    _, cols = report.read_series(granular)
    fz = cols["obstacle.barrier.force_z"]
    row = re.search(r"\| barrier \| force_z \| (\S+) \|", text)
    i = int(np.argmax(np.abs(fz)))
    assert close(float(row.group(1)), fz[i])
    import h5py

    last = report.snapshots(granular)[-1][1]
    with h5py.File(last, "r") as f:
        x = f["particles"]["position"][:, 0]
        r = f["particles"]["radius"][:]
    assert f"{len(x)} grains" in text
    assert f"upstream of pier (centre x < 0.14 m): {int((x < 0.14).sum())} grains" in text
    assert f"upstream of barrier (centre x < 0.26 m): {int((x < 0.26).sum())} grains" in text
    assert close(summary_value(text, "run-out (largest front position):"), max(
        float((h5py.File(s, "r")["particles"]["position"][:, 0] + h5py.File(s, "r")["particles"]["radius"][:]).max())
        for _, s in report.snapshots(granular)))
    assert (x + r).max() > 0


def test_report_without_snapshots_or_obstacles(dambreak, tmp_path):
    d = tmp_path / "bare"
    os.makedirs(d)
    shutil.copy(os.path.join(dambreak, "series.csv"), d)
    # a series without obstacle columns
    lines = open(d / "series.csv").read().splitlines()
    head = lines[0].split(",")
    keep = [i for i, c in enumerate(head) if not c.startswith("obstacle.")]
    with open(d / "series.csv", "w") as fh:
        for ln in lines:
            v = ln.split(",")
            fh.write(",".join(v[i] for i in keep) + "\n")
    res = report.make_report(str(d))
    assert res["plots"] == ["front.png"]
    text = open(d / "report" / "summary.md").read()
    assert "No obstacle force plot: the run has no named obstacle." in text
    assert "No side view: the run has no snapshots." in text
    assert "No flow depth plot: the run has no obstacle with a known shape." in text


def test_report_not_a_run(tmp_path):
    p = run_cli(["report", str(tmp_path)], check=False)
    assert p.returncode == 2 and "neither series.csv nor snapshots" in p.stderr
    p = run_cli(["report", str(tmp_path / "nope")], check=False)
    assert p.returncode == 2 and "is not a directory" in p.stderr


def test_helpers():
    # wall_seconds starts again at 0 after a restart: the intervals still add up
    assert list(report.wall_intervals([0.0, 2.0, 5.0, 1.0, 4.0])) == [0.0, 2.0, 3.0, 1.0, 3.0]
    assert math.isclose(report.mean_mlups([0.0, 2.0, 5.0, 1.0], [0.0, 10.0, 20.0, 40.0]),
                        (10 * 2 + 20 * 3 + 40 * 1) / 6)
    t = np.linspace(0, 1, 11)
    assert np.allclose(report.front_speed(t, 0.5 + 2.0 * t), 2.0)
    assert report.static_rows(5) == 1 and report.static_rows(11) == 2 and report.static_rows(30) == 3
    assert report.peak([1.0, -3.0, 2.0]) == (1, -3.0)
    lo, hi = report.obstacle_box({"shape": "cylinder", "base": [0.15, 0.03, 0.0], "axis": "z", "radius": 0.01,
                                  "height": 0.05})
    assert np.allclose(lo, [0.14, 0.02, 0.0]) and np.allclose(hi, [0.16, 0.04, 0.05])
