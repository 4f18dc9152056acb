"""Bad input and interruptions (issue 15): refused early with one line and the right exit
code, through the command line, from `check` as well as from `run`; Ctrl-C checkpoints and
exits 130; a damaged checkpoint is refused; plots fill the figure with units; bench --quick.
"""
import os
import re
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from mpirun import MPIEXEC, REPO, run_cli

SCENES = os.path.join(REPO, "tests", "scenes")
INVARIANCE = os.path.join(SCENES, "invariance.toml")
DAMBREAK = os.path.join(REPO, "jobs", "scenes", "dam_break.toml")
HUGE = ["--set", "domain.size=[10.0, 10.0, 10.0]", "--set", "domain.dx=0.001"]


def cli(args, ranks=1, env=None, timeout=200):
    return run_cli(args, ranks=ranks, env=env, timeout=timeout, check=False)


def one_line(p, code, *needles):
    """Exit `code`, no traceback, the message on one line (rank 0's, with 2 ranks) holding the needles."""
    assert p.returncode == code, (p.returncode, p.stdout[-2000:], p.stderr[-3000:])
    assert "Traceback" not in p.stderr and "backtrace" not in p.stderr, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip() and not ln.startswith("Abort(")]
    assert len(lines) == 1, p.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


# --------------------------------------------------------------------------- memory

def test_memory_refused_by_check_and_run_before_allocating():
    p = cli(["check", DAMBREAK, *HUGE])
    line = one_line(p, 2, "memory: the run needs", "per rank on 1 rank(s)", "are available", "coarser domain.dx",
                    "more ranks")
    assert "verdict" not in p.stdout
    t = time.monotonic()
    p = cli(["run", DAMBREAK, "--out", "/tmp/parlbm-never-written", *HUGE])
    assert time.monotonic() - t < 30
    assert one_line(p, 2).split(" are available")[0].rsplit(",", 1)[0] == \
        line.split(" are available")[0].rsplit(",", 1)[0]  # the same figure (MemAvailable moves)
    assert not os.path.exists("/tmp/parlbm-never-written")


def test_check_prints_the_figure_per_rank_and_node():
    fine = ["--set", "domain.dx=0.0002", "--set", "time.dt=5e-5"]  # 240 x 120 x 120 cells: the arrays outweigh the processes
    one = cli(["check", INVARIANCE, *fine, "--ranks", "1"])
    four = cli(["check", INVARIANCE, *fine, "--ranks", "4"])
    per = [float(re.search(r"memory estimate \(MB\)\s+([0-9.]+) per rank", p.stdout).group(1)) for p in (one, four)]
    assert "process grid            [4, 1, 1] on 4 rank(s), largest block 60 x 120 x 120 cells" in four.stdout
    assert per[1] < per[0] / 2  # a quarter of the lattice each (plus the process itself)
    # 4 ranks fit in this much spread over 2 nodes, not all on one node; 1 rank alone does not fit
    limit = int(per[1] * 2.3)
    assert per[0] > limit
    lim = {"PARLBM_MEMORY_LIMIT": f"{limit}MB"}
    assert cli(["check", INVARIANCE, *fine, "--ranks", "4", "--ranks-per-node", "2"], env=lim).returncode == 0
    one_line(cli(["check", INVARIANCE, *fine, "--ranks", "4", "--ranks-per-node", "4"], env=lim), 2,
             "per rank on 4 rank(s)", "for 4 rank(s) on this node", f"are available (PARLBM_MEMORY_LIMIT={limit}MB)",
             "2 such rank(s) would fit")
    one_line(cli(["check", INVARIANCE, *fine, "--ranks", "1"], env=lim), 2, "per rank on 1 rank(s)",
             "coarser domain.dx", "more ranks")


def test_memory_refused_on_two_ranks_sharing_a_node():
    p = cli(["check", INVARIANCE, "--ranks", "2"])
    per = float(re.search(r"([0-9.]+) per rank", p.stdout).group(1))
    env = {"PARLBM_MEMORY_LIMIT": f"{int(per * 1.5)}MB"}
    p = cli(["run", INVARIANCE, "--out", "/tmp/parlbm-never-written-2", "--quiet"], ranks=2, env=env)
    one_line(p, 2, "memory:", "for 2 rank(s) on this node", "1 such rank(s) would fit")


# --------------------------------------------------------------------------- particles

GRANULAR = """
name = "two"
[domain]
size = [0.04, 0.04, 0.04]
dx = 0.004
periodic = [false, false, false]
gravity = [0.0, 0.0, -9.81]
[time]
end = 0.01
[boundary]
x_min = "no_slip"
x_max = "no_slip"
y_min = "no_slip"
y_max = "no_slip"
z_min = "no_slip"
z_max = "no_slip"
[[obstacle]]
name = "post"
shape = "box"
min = [0.0, 0.0, 0.0]
max = [0.008, 0.008, 0.04]
[particles]
[[particles.material]]
name = "glass"
density = 2500.0
young_modulus = 1.0e5
[[particles.particle]]
position = [0.02, 0.02, 0.02]
diameter = 0.004
material = "glass"
[[particles.particle]]
position = [0.02, 0.02, 0.02]
diameter = 0.004
material = "glass"
[output]
every = 0.005
fields = []
particles = true
"""


@pytest.fixture
def granular(tmp_path):
    path = tmp_path / "two.toml"
    path.write_text(GRANULAR)
    return str(path)


@pytest.mark.parametrize("sets, needles", [
    ([], ["id 0 (particles.particle[0]) at (0.02, 0.02, 0.02) m", "id 1 (particles.particle[1])", "coincide",
          "particles.relax_overlaps = true"]),
    (["particles.particle[1].position=[0.023, 0.02, 0.02]"], ["overlap by 0.001 m"]),
    (["particles.particle[1].position=[0.03, 0.02, 0.0015]"], ["id 1", "cuts 0.0005 m into the wall z_min"]),
    (["particles.particle[1].position=[0.0095, 0.004, 0.02]"], ['cuts 0.0005 m into the obstacle "post"']),
], ids=["coincident", "overlap", "wall", "obstacle"])
def test_bad_placement_refused(granular, sets, needles):
    args = [a for s in sets for a in ("--set", s)]
    line = one_line(cli(["check", granular, *args]), 2, "scene error: particles:", "tolerance 0.001", *needles)
    assert one_line(cli(["run", granular, "--out", "/tmp/parlbm-never-written-3", *args]), 2) == line


def test_overlap_across_a_periodic_boundary(tmp_path):
    text = GRANULAR.replace("periodic = [false, false, false]", "periodic = [true, false, false]")
    text = text.replace('x_min = "no_slip"\nx_max = "no_slip"\n', "")
    text = text.replace("[[obstacle]]", "[[obstacle_unused]]").split("[[obstacle_unused]]")[0] + \
        "[particles]" + text.split("[particles]")[1]
    path = tmp_path / "periodic.toml"
    path.write_text(text)
    sets = ["--set", "particles.particle[0].position=[0.001, 0.02, 0.02]",
            "--set", "particles.particle[1].position=[0.039, 0.02, 0.02]"]
    one_line(cli(["check", str(path), *sets]), 2, "id 1 (particles.particle[1]) at (0.039, 0.02, 0.02) m and id 0",
             "overlap by 0.002 m")
    p = cli(["run", str(path), "--out", str(tmp_path / "run"), "--steps", "5", *sets,
             "--set", "particles.relax_overlaps=true"])
    assert p.returncode == 0 and "2 particle(s) moved apart" in p.stdout, p.stderr


def test_touching_particles_are_accepted(granular):
    p = cli(["check", granular, "--set", "particles.particle[1].position=[0.024, 0.02, 0.02]"])
    assert p.returncode == 0, p.stderr


def test_relax_overlaps_pushes_apart_before_the_run(granular, tmp_path):
    out = str(tmp_path / "run")
    p = cli(["run", granular, "--out", out, "--steps", "20", "--set", "particles.relax_overlaps=true"])
    assert p.returncode == 0, p.stderr
    assert "particles.relax_overlaps: 2 particle(s) moved apart before the run" in p.stdout
    snaps = sorted(os.listdir(os.path.join(out, "snapshots")))
    with h5py.File(os.path.join(out, "snapshots", [n for n in snaps if n.endswith(".h5")][-1])) as f:
        x, v = f["particles/position"][()], f["particles/velocity"][()]
    assert np.linalg.norm(x[0] - x[1]) >= 0.004 * (1 - 1e-3)
    assert np.abs(v).max() < 0.05  # not shot apart (falling for 20 steps only)


def test_zero_distance_in_the_contact_kernel_does_not_crash(granular):
    """Two coincident particles given to the DEM directly (the scene check bypassed): finite
    forces, opposite normals, no SIGFPE."""
    from parlbm.dem import Granular
    from parlbm.scene import load_scene

    sc = load_scene(granular, ["particles.particle[1].position=[0.03, 0.03, 0.03]"])
    import dataclasses

    parts = sc.particles.particles
    coincident = (parts[0], dataclasses.replace(parts[1], position=parts[0].position))
    sc = dataclasses.replace(sc, particles=dataclasses.replace(sc.particles, particles=coincident))
    g = Granular(sc, None)
    for _ in range(5):
        g.step()
    x = g.store.x[:g.store.n]
    assert np.isfinite(x).all() and x[0, 0] != x[1, 0]


# --------------------------------------------------------------------------- user errors

@pytest.mark.parametrize("ranks", [1, 2])
def test_process_grid_that_does_not_match_the_ranks(ranks):
    sets = ["--set", "parallel.grid=[3, 1, 1]"]
    msg = f"parallel.grid = [3, 1, 1] has 3 blocks but the job has {ranks} rank(s)"
    if ranks == 1:
        one_line(cli(["check", INVARIANCE, *sets]), 2, msg)
        assert cli(["check", INVARIANCE, *sets, "--ranks", "3"]).returncode == 0
    one_line(cli(["run", INVARIANCE, "--out", "/tmp/parlbm-never-written-4", "--quiet", *sets], ranks=ranks), 2, msg)


@pytest.mark.parametrize("ranks", [1, 2])
def test_unwritable_output_folder(tmp_path, ranks):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    out = str(blocker / "out")
    msg = f"--out {out}: cannot write the output folder: Not a directory"
    if ranks == 1:
        one_line(cli(["check", INVARIANCE, "--out", out]), 2, msg)
    one_line(cli(["run", INVARIANCE, "--out", out, "--quiet"], ranks=ranks), 2, msg)


@pytest.mark.parametrize("sets, needle", [
    (["obstacle[0].min=[0.0, 0.0, 0.0]", "obstacle[0].max=[0.048, 0.024, 0.024]"],
     "the obstacles cover every cell of the domain"),
    (["fluid.fill=[{shape = \"box\", min = [0.016, 0.0, 0.0], max = [0.02, 0.012, 0.009]}]"],
     "no cell centre of the [[fluid.fill]] bodies lies outside the obstacles"),
], ids=["obstacle_covers_all", "fill_inside_obstacle"])
def test_scene_without_a_fluid_cell(sets, needle):
    args = [a for s in sets for a in ("--set", s)]
    one_line(cli(["check", INVARIANCE, *args]), 2, "fluid: ", needle, "fluid mass 0")
    one_line(cli(["run", INVARIANCE, "--out", "/tmp/parlbm-never-written-5", "--quiet", *args]), 2, needle)


# --------------------------------------------------------------------------- Ctrl-C

LONG = ["--set", "time.end=3.0", "--set", "output.every=0.01", "--quiet"]


def _spawn(args, ranks):
    cmd = [sys.executable, "-m", "parlbm", *args]
    if ranks > 1:
        cmd = [MPIEXEC, "-n", str(ranks), *cmd]
    return subprocess.Popen(cmd, cwd=REPO, env=dict(os.environ, NUMBA_NUM_THREADS="1"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def _wait_for(path, p, limit=120):
    t = time.monotonic()
    while not os.path.exists(path):
        assert p.poll() is None, p.communicate()
        assert time.monotonic() - t < limit
        time.sleep(0.02)


@pytest.mark.parametrize("ranks, target", [(1, "process"), (2, "ranks"), (2, "mpiexec")])
def test_sigint_checkpoints_and_exits_130(tmp_path, ranks, target):
    """Ctrl-C: the terminal sends SIGINT to mpiexec, which forwards it to every rank (hydra
    puts the ranks in their own sessions); srun delivers it to every task ("ranks"). MPICH's
    mpiexec does not always pass the ranks' exit code on after it forwarded a signal itself
    (0 about one time in three here, the ranks exiting 130): there the code is 130 or 0."""
    from parlbm.checkpoint import is_complete
    from test_signals import rank_pids

    out = str(tmp_path / "run")
    p = _spawn(["run", INVARIANCE, "--out", out, *LONG], ranks)
    try:
        _wait_for(os.path.join(out, "snapshots", "00000100.h5"), p)
        for pid in (rank_pids(p.pid) if target == "ranks" else [p.pid]):
            os.kill(pid, signal.SIGINT)
        stdout, stderr = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.communicate()
    assert p.returncode in ((130, 0) if target == "mpiexec" else (130,)), (p.returncode, stderr[-3000:])
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    m = re.findall(r"stopped by SIGINT at step (\d+): checkpoint (\S+)", stdout)
    assert len(m) == 1, (stdout, stderr)  # once (rank 0 prints; every rank took part)
    assert is_complete(m[0][1]) and m[0][1].endswith(f"{int(m[0][0]):08d}")
    # and it restarts from there
    p = cli(["run", INVARIANCE, "--restart", os.path.join(out, "checkpoints"), "--steps", "10", *LONG], ranks=ranks)
    assert p.returncode == 0, p.stderr


def test_second_sigint_stops_at_once():
    """After a first Ctrl-C (the run is stopping: a checkpoint may be being written) a second
    one ends the process at once with exit 130 (signals sent one after the other to a process
    with the run's handlers; back-to-back signals would merge into one)."""
    code = ("import os, signal, time\n"
            "from parlbm.checkpoint import StopRequest\n"
            "s = StopRequest().install()\n"
            "os.kill(os.getpid(), signal.SIGINT)\n"
            "time.sleep(0.1)\n"
            "assert s.received == 'SIGINT'\n"
            "print('first handled', flush=True)\n"
            "os.kill(os.getpid(), signal.SIGINT)\n"
            "time.sleep(5)\n"
            "print('not stopped')\n")
    t = time.monotonic()
    p = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert p.returncode == 130, (p.stdout, p.stderr)
    assert p.stdout == "first handled\n" and time.monotonic() - t < 5
    assert p.stderr == "second interrupt (SIGINT): stopping at once, without a checkpoint\n"


# --------------------------------------------------------------------------- checkpoints

@pytest.fixture(scope="module")
def checkpointed(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("ck") / "run")
    run_cli(["run", INVARIANCE, "--out", out, "--steps", "20", "--quiet"], ranks=1)
    return out


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    ck = os.path.join(dst, "checkpoints")
    return os.path.join(ck, sorted(n for n in os.listdir(ck) if n.isdigit())[-1])


@pytest.mark.parametrize("ranks", [1, 2])
def test_changed_byte_is_refused_with_the_dataset_name(checkpointed, tmp_path, ranks):
    folder = _copy(checkpointed, str(tmp_path / "run"))
    state = os.path.join(folder, "state.h5")
    size = os.path.getsize(state)
    with h5py.File(state, "r+") as f:
        d = f["fluid/f"]
        v = d[3, 10, 5, 7]
        d[3, 10, 5, 7] = np.nextafter(v, 2.0)  # one population, last bit
    assert os.path.getsize(state) == size
    p = cli(["run", INVARIANCE, "--restart", folder, "--steps", "5", "--quiet"], ranks=ranks)
    one_line(p, 5, "the checkpoint is damaged: dataset fluid/f does not match its checksum")


def test_intact_checkpoint_restarts_on_two_ranks(checkpointed, tmp_path):
    """The checksum of a checkpoint written on 1 rank is verified on 2 (decomposition-independent)."""
    folder = _copy(checkpointed, str(tmp_path / "run"))
    p = cli(["run", INVARIANCE, "--restart", folder, "--steps", "5", "--quiet"], ranks=2)
    assert p.returncode == 0, p.stderr


def test_truncated_checkpoint_says_damaged_or_truncated(checkpointed, tmp_path):
    folder = _copy(checkpointed, str(tmp_path / "run"))
    state = os.path.join(folder, "state.h5")
    with open(state, "r+b") as fh:
        fh.truncate(os.path.getsize(state) // 2)
    p = cli(["run", INVARIANCE, "--restart", folder, "--steps", "5", "--quiet"])
    line = one_line(p, 5, "the checkpoint is damaged or truncated", "state.h5 has")
    assert "being written" not in line


# --------------------------------------------------------------------------- plots, bench

def test_field_slice_fills_the_figure_with_units_and_robust_colours(tmp_path):
    pytest.importorskip("matplotlib")
    import matplotlib.image as mpimg

    out = str(tmp_path / "run")
    run_cli(["run", INVARIANCE, "--out", out, "--steps", "100", "--quiet", "--set", "output.every=0.005"], ranks=1)
    png = str(tmp_path / "slice.png")
    p = cli(["plot", out, "--field", "velocity", "--slice", "y=0.012", "--out", png])
    assert p.returncode == 0, p.stderr
    img = mpimg.imread(png)[..., :3]
    h, w = img.shape[:2]
    ink = (img < 0.95).any(axis=2)
    # the left half holds the image (not an empty margin): most of its middle rows are coloured
    assert ink[h // 4: 3 * h // 4, w // 8: w // 2].mean() > 0.5
    from parlbm.plot import color_range, field_slice

    a = field_slice(out, "velocity", "y=0.012", liquid_only=True)[0]
    lo, hi, how = color_range(a, "velocity")
    assert how.startswith("1st-99th percentile") and hi < np.nanmax(a)  # the lid's corner cells saturate
    from parlbm.plot import FIELD_UNITS

    assert FIELD_UNITS["velocity"] == "m/s"


def test_bench_quick_is_quick(tmp_path):
    t = time.monotonic()
    p = cli(["bench", "--quick", "--json", str(tmp_path / "b.json")], timeout=120)
    took = time.monotonic() - t
    assert p.returncode == 0, p.stderr[-2000:]
    # 5-13 s measured (13 s with other jobs on the 2 cores); the bound catches a quick mode that
    # runs the full-size cases, not a slow machine
    assert took < 60, f"bench --quick took {took:.1f} s"
