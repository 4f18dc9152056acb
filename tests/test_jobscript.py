"""`python -m parlbm jobscript`: every rendered script passes `bash -n`, the values land where they
should, the scripts run their srun line (a stand-in srun here; tests/test_slurm.py uses a real
SLURM), and bad input is refused with one line and exit code 2."""
import os
import re
import subprocess
import sys

import pytest

from mpirun import REPO, run_cli

SCENE = os.path.join(REPO, "tests", "scenes", "dambreak_small.toml")
BASE = ["jobscript", SCENE, "--nodes", "3", "--tasks-per-node", "8", "--time", "02:00:00"]


def cli(args, cwd, check=True):
    """`python -m parlbm ARGS` run in folder cwd (the job scripts' working directory)."""
    p = subprocess.run([sys.executable, "-m", "parlbm", *args], cwd=cwd, capture_output=True, text=True, timeout=120)
    if check:
        assert p.returncode == 0, p.stderr
    return p


def render(tmp_path, *extra, name="job.sh"):
    out = tmp_path / name
    p = cli([*BASE, *extra, "-o", str(out)], tmp_path)
    assert p.stdout.strip() == f"wrote {out}"
    text = out.read_text()
    subprocess.run(["bash", "-n", str(out)], check=True)
    assert "{{" not in text and os.access(out, os.X_OK)
    return out, text


def sbatch_options(text):
    return dict(re.findall(r"^#SBATCH --([a-z-]+)=(.*)$", text, re.M))


def test_batch(tmp_path):
    out, text = render(tmp_path, "--cpus-per-task", "4", "--partition", "short", "--account", "geo1",
                       "--set", "time.end=0.5", "--out", "runs/db")
    o = sbatch_options(text)
    assert o["nodes"] == "3" and o["ntasks-per-node"] == "8" and o["cpus-per-task"] == "4"
    assert o["time"] == "02:00:00" and o["signal"] == "B:USR1@360"  # 5% of 2 h
    assert o["partition"] == "short" and o["account"] == "geo1" and o["job-name"] == "dambreak_small"
    assert "#SBATCH --requeue" in text
    assert "export NUMBA_NUM_THREADS=${SLURM_CPUS_PER_TASK:-4}" in text
    assert f"OUT={tmp_path}/runs/db" in text and f"cd {tmp_path} ||" in text and f"SCENE={SCENE}" in text and f"PYTHON={sys.executable}" in text
    assert "SETS=(--set time.end=0.5)" in text
    assert re.search(r"^srun --mpi=pmi2 --kill-on-bad-exit=1 \"\$PYTHON\" -m parlbm run ", text, re.M)
    p = run_cli([*BASE])  # printed when there is no -o
    assert p.stdout.startswith("#!/bin/bash") and "#SBATCH --nodes=3" in p.stdout


def test_signal_seconds(tmp_path):
    for t, s in (("00:10:00", 60), ("1-00:00:00", 600), ("03:00:00", 540)):
        _, text = render(tmp_path, "--time", t)
        assert sbatch_options(text)["signal"] == f"B:USR1@{s}", t
    _, text = render(tmp_path, "--signal-seconds", "900")
    assert sbatch_options(text)["signal"] == "B:USR1@900"


def test_array(tmp_path):
    _, text = render(tmp_path, "--array", "domain.dx=0.002,0.001,0.0005", "--cpus-per-task", "2")
    o = sbatch_options(text)
    assert o["array"] == "0-2" and o["cpus-per-task"] == "2"
    assert "KEY=domain.dx" in text and "VALUES=(0.002 0.001 0.0005)" in text
    assert "NAMES=(dx=0.002 dx=0.001 dx=0.0005)" in text
    assert '--set "$KEY=$VALUE"' in text


def test_chain(tmp_path):
    out, text = render(tmp_path, "--kind", "chain", "--segments", "4")
    assert "SEGMENTS=${1:-4}" in text and "--dependency=afterok" in text
    inner = text.split("<<'PARLBM_BATCH_SCRIPT'\n", 1)[1].split("\nPARLBM_BATCH_SCRIPT\n", 1)[0]
    assert inner.startswith("#!/bin/bash") and "REQUEUE=${PARLBM_REQUEUE:-0}" in inner  # a chain does not requeue
    (tmp_path / "inner.sh").write_text(inner)
    subprocess.run(["bash", "-n", str(tmp_path / "inner.sh")], check=True)


def fake_bin(tmp_path, log):
    """A folder with stand-ins for srun and sbatch that record their arguments."""
    b = tmp_path / "bin"
    b.mkdir(exist_ok=True)
    (b / "srun").write_text(f'#!/bin/bash\necho "srun $* NUMBA_NUM_THREADS=$NUMBA_NUM_THREADS '
                            f'SRUN_CPUS_PER_TASK=$SRUN_CPUS_PER_TASK" >> {log}\n')
    (b / "sbatch").write_text(f'#!/bin/bash\nn=$(grep -c sbatch {log} 2>/dev/null || true)\n'
                              f'echo "sbatch $*" >> {log}\necho $((100 + n))\n')
    for f in ("srun", "sbatch"):
        os.chmod(b / f, 0o755)
    return str(b)


def run_script(path, tmp_path, log, env=None, args=()):
    e = dict(os.environ, PATH=fake_bin(tmp_path, log) + os.pathsep + os.environ["PATH"], **(env or {}))
    e.pop("SLURM_CPUS_PER_TASK", None)
    return subprocess.run(["bash", str(path), *args], env=e, capture_output=True, text=True, timeout=120)


def test_scripts_run_their_srun_line(tmp_path):
    log = tmp_path / "calls.log"
    out, _ = render(tmp_path, "--cpus-per-task", "3", "--set", "time.end=0.01", "--out", str(tmp_path / "r"))
    p = run_script(out, tmp_path, log, {"SLURM_JOB_ID": "7"})
    assert p.returncode == 0, p.stdout + p.stderr
    call = log.read_text().splitlines()[0]
    assert call == (f"srun --mpi=pmi2 --kill-on-bad-exit=1 {sys.executable} -m parlbm run {SCENE} --out "
                    f"{tmp_path / 'r'} --set time.end=0.01 NUMBA_NUM_THREADS=3 SRUN_CPUS_PER_TASK=3")
    # with a complete checkpoint the job goes on from it
    ck = tmp_path / "r" / "checkpoints" / "00000010"
    ck.mkdir(parents=True)
    (ck / "COMPLETE").write_text("{}")
    log.unlink()
    p = run_script(out, tmp_path, log)
    assert "continuing from the newest checkpoint" in p.stdout
    assert log.read_text().split(" NUMBA")[0].endswith(f"--restart {tmp_path / 'r' / 'checkpoints'}")
    # array task 1 gets the second value and its own folder
    out, _ = render(tmp_path, "--array", "fluid.viscosity=0.1,0.2", "--out", str(tmp_path / "s"), name="a.sh")
    log.unlink()
    p = run_script(out, tmp_path, log, {"SLURM_ARRAY_TASK_ID": "1"})
    assert p.returncode == 0, p.stderr
    assert f"--out {tmp_path / 's' / 'viscosity=0.2'} --set fluid.viscosity=0.2" in log.read_text()
    # the chain submits K jobs, each after the one before
    out, _ = render(tmp_path, "--kind", "chain", "--segments", "3", name="c.sh")
    log.unlink()
    p = run_script(out, tmp_path, log)
    assert p.returncode == 0, p.stderr
    assert "segment 3 of 3: job 102 (after the previous one ends with exit code 0)" in p.stdout
    calls = [c for c in log.read_text().splitlines() if c.startswith("sbatch")]
    batch = str(tmp_path / "dambreak_small.sbatch")
    assert calls == [f"sbatch --parsable {batch}", f"sbatch --parsable --dependency=afterok:100 {batch}",
                     f"sbatch --parsable --dependency=afterok:101 {batch}"]
    subprocess.run(["bash", "-n", batch], check=True)


@pytest.mark.parametrize("extra, message", [
    (["--time", "2:00"], "--time 2:00: must be HH:MM:SS or D-HH:MM:SS"),
    (["--time", "01:75:00"], "minutes and seconds must be below 60"),
    (["--time", "00:01:00"], "the checkpoint signal 60 s before the limit leaves too little"),
    (["--nodes", "0"], "--nodes 0: must be a whole number >= 1"),
    (["--tasks-per-node", "two"], "--tasks-per-node two: must be a whole number >= 1"),
    (["--cpus-per-task", "-1"], "--cpus-per-task -1: must be a whole number >= 1"),
    (["--partition", "a b"], "--partition 'a b': only letters"),
    (["--kind", "array"], "--kind array needs --array KEY=V1,V2"),
    (["--kind", "chain", "--array", "domain.dx=1"], "--array goes with --kind array"),
    (["--array", "domain.dx"], "--array domain.dx: must be KEY=V1,V2"),
    (["--array", "domain.dx=0.002,"], "must be KEY=V1,V2"),
    (["--set", "fluid.viscosity=-1"], "fluid.viscosity"),
    (["--array", "fluid.viscosity=0.1,-1"], "fluid.viscosity"),
])
def test_bad_input(tmp_path, extra, message):
    p = run_cli([*BASE, *extra, "-o", str(tmp_path / "x.sh")], check=False)
    assert p.returncode == 2, p.stderr
    assert message in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert not (tmp_path / "x.sh").exists()


def test_missing_scene(tmp_path):
    p = run_cli(["jobscript", str(tmp_path / "no.toml"), "--nodes", "1", "--tasks-per-node", "1",
                 "--time", "01:00:00"], check=False)
    assert p.returncode == 2 and "no such file" in p.stderr
