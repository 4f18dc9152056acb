"""A real SLURM on localhost (tools/slurm_local.sh): a rendered job script runs a small scene on
2 tasks under sbatch/srun; a longer job gets USR1 (`scancel --signal=USR1 --batch`), checkpoints
and exits 0; a resubmission (and, in the second test, the script's own requeue) continues it to
the same final state, bit for bit, as an uninterrupted run.

The daemons are started here unless they already run (tools/run_tests.sh starts them before the
tests and stops them after), and stopped again by whoever started them. The tests skip only when
SLURM cannot be installed (not root, or apt fails), with that reason, and never under CI
(the environment variable CI set), where that is a failure.
"""
import csv
import glob
import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from mpirun import REPO, run_cli

SCRIPT = os.path.join(REPO, "tools", "slurm_local.sh")
SCENE = os.path.join(REPO, "tests", "scenes", "dambreak_small.toml")
WALL_CLOCK = {"wall_seconds", "mlups", "imbalance"}  # columns that differ between equal runs
STUCK = {"PartitionConfig", "PartitionNodeLimit", "BadConstraints", "ReqNodeNotAvail", "Resources_Unavailable"}
LONG = ["--set", "time.end=0.06", "--set", "output.every=0.01"]  # 1200 steps, a row every 200


@pytest.fixture(scope="module")
def slurm():
    env = dict(os.environ, SLURM_CONF=os.environ.get("PARLBM_SLURM_DIR", "/tmp/parlbm-slurm") + "/slurm.conf")
    started = False
    if subprocess.run([SCRIPT, "status"], env=env, capture_output=True, timeout=60).returncode != 0:
        p = subprocess.run([SCRIPT, "start"], env=env, capture_output=True, text=True, timeout=600)
        if p.returncode != 0:
            # a user without root (or without a package mirror) is told why the tier did not
            # run; CI (CI set, as .ci/run's callers do) must run it, so there it fails
            if ("Install them as root" in p.stderr or "cannot install SLURM" in p.stderr) and not os.environ.get("CI"):
                pytest.skip("SLURM cannot be installed here: " + " ".join(p.stderr.split()))
            raise AssertionError(f"tools/slurm_local.sh start failed ({p.returncode}):\n{p.stdout}\n{p.stderr}")
        started = True
    m = re.search(r"export SLURM_CONF=(\S+)", subprocess.run([SCRIPT, "env"], env=env, capture_output=True,
                                                             text=True).stdout)
    env["SLURM_CONF"] = m.group(1)
    env.pop("PARLBM_REQUEUE", None)
    yield env
    if started:
        subprocess.run([SCRIPT, "stop"], env=env, timeout=120)


def render(tmp_path, out, *sets, name="job.sbatch"):
    path = tmp_path / name
    subprocess.run([sys.executable, "-m", "parlbm", "jobscript", SCENE, "--nodes", "1", "--tasks-per-node", "2",
                    "--time", "00:10:00", "--out", str(out), *sets, "-o", str(path)],
                   cwd=tmp_path, check=True, capture_output=True, timeout=120)
    return path


def sbatch(env, script, *opts):
    p = subprocess.run(["sbatch", "--parsable", *opts, str(script)], env=env, capture_output=True, text=True,
                       timeout=60, cwd=os.path.dirname(script))
    assert p.returncode == 0, p.stderr
    return p.stdout.strip().split(";")[0]


def job_info(env, job):
    text = subprocess.run(["scontrol", "show", "job", job], env=env, capture_output=True, text=True).stdout
    return dict(re.findall(r"(\w+)=(\S+)", text))


def wait_state(env, job, states, timeout=150):
    """Wait until the job's state is one of `states`; returns its scontrol fields."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        info = job_info(env, job)
        if info.get("JobState") in states:
            return info
        if info.get("JobState") == "PENDING" and info.get("Reason") in STUCK:
            subprocess.run(["scancel", job], env=env)
            raise AssertionError(f"job {job} can never start ({info['Reason']}): {info}")
        time.sleep(0.5)
    subprocess.run(["scancel", job], env=env)
    raise AssertionError(f"job {job} not {states} after {timeout} s: {job_info(env, job)}")


def log_of(tmp_path, job):
    (path,) = glob.glob(str(tmp_path / f"slurm-*-{job}.out"))
    return open(path).read()


def rows(path):
    with open(path, newline="") as fh:
        return [{k: v for k, v in r.items() if k not in WALL_CLOCK} for r in csv.DictReader(fh)]


def series_rows(out):
    p = os.path.join(out, "series.csv")
    return len(rows(p)) if os.path.exists(p) else 0


def assert_same_final_state(out, ref):
    import h5py

    assert rows(os.path.join(out, "series.csv")) == rows(os.path.join(ref, "series.csv"))
    last = sorted(glob.glob(os.path.join(out, "snapshots", "*.h5")))[-1]
    last_ref = sorted(glob.glob(os.path.join(ref, "snapshots", "*.h5")))[-1]
    assert os.path.basename(last) == os.path.basename(last_ref)
    with h5py.File(last, "r") as a, h5py.File(last_ref, "r") as b:
        assert sorted(a["fields"]) == sorted(b["fields"])
        for k in b["fields"]:
            assert np.array_equal(a["fields"][k][...], b["fields"][k][...]), k


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("reference"))
    run_cli(["run", SCENE, "--out", out, "--quiet", *LONG])
    return out


def interrupt(env, tmp_path, job, out):
    """Wait until the job has written 2 series rows, send USR1 to its batch shell, wait for it to stop."""
    t0 = time.monotonic()
    while series_rows(out) < 2:
        assert time.monotonic() - t0 < 150, f"job {job} wrote no series rows: {job_info(env, job)}"
        assert job_info(env, job).get("JobState") in ("PENDING", "RUNNING"), job_info(env, job)
        time.sleep(0.2)
    subprocess.run(["scancel", "--signal=USR1", "--batch", job], env=env, check=True)


def test_small_scene_on_two_tasks(slurm, tmp_path):
    out = tmp_path / "run"
    script = render(tmp_path, out, "--set", "time.end=0.02", "--set", "output.every=0.01")
    job = sbatch(slurm, script)
    info = wait_state(slurm, job, ("COMPLETED", "FAILED", "CANCELLED", "TIMEOUT", "NODE_FAIL"))
    log = log_of(tmp_path, job)
    assert info["JobState"] == "COMPLETED" and info["ExitCode"] == "0:0", log[-3000:]
    assert "on 2 rank(s), grid [2, 1, 1]" in log and "done: 400 steps" in log
    assert f"parlbm job {job}: exit code 0" in log
    assert series_rows(out) == 3
    assert sorted(os.listdir(out / "snapshots"))[:3] == ["00000000.h5", "00000200.h5", "00000400.h5"]
    import json

    assert json.loads((out / "run.json").read_text())["ranks"] == 2
    assert (out / "report" / "summary.md").exists() and (out / "report" / "side_view.png").exists()


def test_usr1_checkpoints_and_a_resubmission_continues_bit_for_bit(slurm, tmp_path, reference):
    out = tmp_path / "run"
    script = render(tmp_path, out, *LONG)
    env = dict(slurm, PARLBM_REQUEUE="0")
    job = sbatch(env, script)
    interrupt(env, tmp_path, job, str(out))
    info = wait_state(env, job, ("COMPLETED", "FAILED", "CANCELLED", "TIMEOUT"))
    log = log_of(tmp_path, job)
    assert info["JobState"] == "COMPLETED" and info["ExitCode"] == "0:0", log[-3000:]
    m = re.search(r"stopped by SIGUSR1 at step (\d+): checkpoint (\S+)", log)
    assert m, log[-3000:]
    step = int(m.group(1))
    assert 200 <= step < 1200 and os.path.exists(os.path.join(m.group(2), "COMPLETE"))
    assert "requeued" not in log
    job2 = sbatch(env, script)  # the same script again: it goes on from the newest checkpoint
    info = wait_state(env, job2, ("COMPLETED", "FAILED", "CANCELLED", "TIMEOUT"))
    log2 = log_of(tmp_path, job2)
    assert info["JobState"] == "COMPLETED" and info["ExitCode"] == "0:0", log2[-3000:]
    assert f"restarted from {out}/checkpoints/{step:08d} at step {step}" in log2
    assert "done: 1200 steps" in log2
    assert_same_final_state(str(out), reference)


def test_usr1_then_the_job_requeues_itself(slurm, tmp_path, reference):
    out = tmp_path / "run"
    script = render(tmp_path, out, *LONG)
    job = sbatch(slurm, script)
    interrupt(slurm, tmp_path, job, str(out))
    # the requeued job starts again once its credential expired (cred_expire=10 s in the local
    # slurm.conf; 120 s by default on a cluster)
    info = wait_state(slurm, job, ("COMPLETED", "FAILED", "CANCELLED", "TIMEOUT"))
    log = log_of(tmp_path, job)
    assert info["JobState"] == "COMPLETED" and info["ExitCode"] == "0:0" and info["Restarts"] == "1", log[-3000:]
    assert f"parlbm job {job}: stopped at a checkpoint; requeued to go on" in log
    assert "done: 1200 steps" in log
    assert_same_final_state(str(out), reference)
