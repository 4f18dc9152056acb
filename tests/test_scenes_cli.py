"""Every shipped scene (jobs/scenes/*.toml) runs through the command line on 1 and 2 ranks
(and the dam break on 3): exit code 0, the series rows, readable snapshots, and the same
bits on every rank count (fields, particles, series sums).

A few steps each (`--steps`); the physics of each scene is validated elsewhere.
"""
import glob
import os

import numpy as np
import pytest

from mpirun import REPO, run_cli
from parlbm.output import read_series, read_snapshot

SCENES = sorted(glob.glob(os.path.join(REPO, "jobs", "scenes", "*.toml")))
STEPS = 20
# timing columns differ from run to run; everything else is the same bits on any rank count
TIMING = {"wall_seconds", "mlups", "imbalance"}


def run_scene(path, ranks, out):
    p = run_cli(["run", path, "--out", out, "--steps", str(STEPS)], ranks=ranks, timeout=600)
    assert p.returncode == 0
    assert f"step {STEPS}/" in p.stdout  # progress lines (rank 0)
    assert "Traceback" not in p.stderr
    return out


def snapshots(out):
    d = os.path.join(out, "snapshots")
    return sorted(os.path.join(d, n) for n in os.listdir(d) if n.endswith(".h5"))


def check_output(out):
    rows = read_series(os.path.join(out, "series.csv"))
    assert [int(r["step"]) for r in rows][0] == 0 and int(rows[-1]["step"]) == STEPS
    snaps = snapshots(out)
    assert len(snaps) >= 2  # the initial and the last
    last = read_snapshot(snaps[-1])
    assert int(last["attrs"]["step"]) == STEPS
    assert last["fields"] or last["particles"]
    for name, arr in {**last["fields"], **last["particles"]}.items():
        assert np.all(np.isfinite(arr)), name
    assert os.path.exists(os.path.join(out, "snapshots.xdmf"))
    return rows, last


def test_every_scene_is_listed():
    names = {os.path.basename(s) for s in SCENES}
    assert {"dam_break.toml", "slump.toml", "granular_tetra_barrier.toml"} <= names


@pytest.mark.parametrize("scene", SCENES, ids=[os.path.basename(s)[:-5] for s in SCENES])
def test_scene_runs_on_1_and_2_ranks(scene, tmp_path):
    counts = (1, 2, 3) if os.path.basename(scene) == "dam_break.toml" else (1, 2)
    results = {n: check_output(run_scene(scene, n, str(tmp_path / f"r{n}"))) for n in counts}
    rows1, last1 = results[1]
    if "report = true" in open(scene).read():  # output.report: the run ends by writing DIR/report/
        text = open(tmp_path / "r1" / "report" / "summary.md").read()
        for part in ("## Obstacle forces", "## Front and run-out", "## Mass budget", "## Cost"):
            assert part in text, part
    for n in counts[1:]:
        rows, last = results[n]
        assert len(rows) == len(rows1)
        for a, b in zip(rows1, rows):
            assert {k: v for k, v in a.items() if k not in TIMING} == \
                   {k: v for k, v in b.items() if k not in TIMING}, (n, a["step"])
        for group in ("fields", "particles"):
            assert set(last1[group]) == set(last[group])
            for name in last1[group]:
                assert np.array_equal(last1[group][name], last[group][name]), (n, group, name)
