"""`parlbm run` with parallel.balance on 2 ranks: a re-split changes no snapshot, the writers
go on in the same folder (one series header, every snapshot in the XDMF), run.json keeps the
bounds of the re-split, and a checkpoint written after it restarts on another rank count."""
import json
import os

import h5py
import numpy as np

from mpirun import REPO, run_cli
from parlbm.output import read_series
from xdmfcheck import xdmf_problems

SCENE = os.path.join(REPO, "tests", "scenes", "dambreak_small.toml")
# snapshots every 40 steps; the first cuts and one balance check at step 100 on the fallback
# weights (the first interval is not fitted), so the cuts are the same in every run: one set of
# new block shapes.
# PARLBM_BALANCE_FORCE: re-split although a run of 150 steps would not pay for it.
SETS = ["--set", "output.every=0.002", "--set", "output.checkpoint_every=0.005", "--quiet"]
BALANCE = ["--set", "parallel.balance={every=100, threshold=1.000001}"]


def snapshots(out):
    d = os.path.join(out, "snapshots")
    return sorted(n for n in os.listdir(d) if n.endswith(".h5"))


def fields(path):
    with h5py.File(path, "r") as f:
        return {k: f["fields"][k][()] for k in f["fields"]}


def test_balanced_run_writes_what_the_static_one_writes(tmp_path):
    bal, ref = str(tmp_path / "balanced"), str(tmp_path / "static")
    p = run_cli(["run", SCENE, "--out", bal, "--steps", "150", *SETS, *BALANCE], ranks=2,
                env={"PARLBM_BALANCE_FORCE": "1"})
    run_cli(["run", SCENE, "--out", ref, "--steps", "150", *SETS], ranks=2)
    info = json.load(open(os.path.join(bal, "run.json")))
    assert len(info["rebalance"]) == 1, p.stdout
    r = info["rebalance"][0]
    # with balancing the "auto" grid is z slabs (balancer.grid_for), cut from the first step
    # where the fallback cost of the initial fill is equal (balancer.initial_cuts): the liquid
    # at the bottom gets the thinner slab; then the z cuts move
    first = info["load_balance"]["initial_cuts"]
    assert first[:2] == [[0, 64], [0, 8]] and first[2][0] == 0 and 4 <= first[2][1] < 16 and first[2][2] == 32
    assert r["step"] == 100 and r["old_cuts"] == first and r["new_cuts"][2] != first[2]
    assert r["new_cuts"][:2] == [[0, 64], [0, 8]] and r["seconds"] > 0
    assert info["load_balance"]["rebalance_count"] == 1 and info["load_balance"]["cuts"] == r["new_cuts"]
    # the physics did not change: every snapshot to the bit
    assert snapshots(bal) == snapshots(ref) and len(snapshots(bal)) == 5
    for name in snapshots(ref):
        a, b = fields(os.path.join(bal, "snapshots", name)), fields(os.path.join(ref, "snapshots", name))
        assert sorted(a) == sorted(b)
        for k in a:
            assert np.array_equal(a[k], b[k]), (name, k)
    assert xdmf_problems(bal) == []
    with open(os.path.join(bal, "snapshots.xdmf")) as fh:
        assert fh.read().count("<Time ") == 5
    # one header, a row per output time, the re-split counted
    with open(os.path.join(bal, "series.csv")) as fh:
        assert sum(1 for line in fh if line.startswith("time,")) == 1
    rows, rows_ref = read_series(os.path.join(bal, "series.csv")), read_series(os.path.join(ref, "series.csv"))
    assert [r["step"] for r in rows] == [r["step"] for r in rows_ref]
    assert rows[0]["rebalance_count"] == "0" and rows[-1]["rebalance_count"] == "1"
    assert "rebalance_count" not in rows_ref[0]
    for col in ("fluid_mass", "kinetic_energy", "max_velocity", "front_position_x"):
        assert [r[col] for r in rows] == [r[col] for r in rows_ref], col
    # the checkpoint of step 150 (written on the re-split blocks) restarts on 3 ranks
    ckpt = os.path.join(bal, "checkpoints", "00000150")
    run_cli(["run", SCENE, "--restart", ckpt, "--out", str(tmp_path / "again"), "--steps", "40", *SETS], ranks=3)
    run_cli(["run", SCENE, "--restart", os.path.join(ref, "checkpoints", "00000150"), "--out",
             str(tmp_path / "again_ref"), "--steps", "40", *SETS], ranks=2)
    last = snapshots(str(tmp_path / "again"))[-1]
    assert last == "00000190.h5" and snapshots(str(tmp_path / "again_ref"))[-1] == last
    a = fields(os.path.join(str(tmp_path / "again"), "snapshots", last))
    b = fields(os.path.join(str(tmp_path / "again_ref"), "snapshots", last))
    for k in a:
        assert np.array_equal(a[k], b[k]), k


def test_balanced_scene_runs_on_one_rank():
    """parallel.balance on one rank: nothing to balance, the equal (single) block."""
    from mpi4py import MPI

    from parlbm.runner import Run
    from parlbm.scene import load_scene

    run = Run(load_scene(SCENE, ["parallel.balance={every=10, threshold=1.1}"]), MPI.COMM_SELF, None, progress=False)
    run.run(20)
    assert run.grid.dims == (1, 1, 1) and run.grid.z_capacity is None and run.sim.step == 20
