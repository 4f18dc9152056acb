"""Checkpoint/restart (parlbm.checkpoint): exact restarts on the same and other rank counts,
the state registry, atomic writes, crash (SIGKILL) safety and I/O faults.

The exactness tests compare a straight 400-step run with 200 steps + restart + 200 steps:
every snapshot field bit for bit and every series value except the timing columns.  A
component whose state is missing from Run.state() makes them fail (see
test_a_forgotten_state_entry_is_detected), and test_every_changing_attribute_is_covered
fails when a step changes an attribute that the checkpoint neither keeps nor lists as derived.
"""
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
from mpi4py import MPI

from mpirun import MPIEXEC, REPO, run_cli
from parlbm import checkpoint
from parlbm.checkpoint import COVERAGE, CheckpointError, list_checkpoints, read_checkpoint, write_checkpoint
from parlbm.output import read_series
from parlbm.runner import Run
from parlbm.scene import load_scene

SCENE = os.path.join(REPO, "tests", "scenes", "invariance.toml")


def _hb_scene():
    """The invariance scene with a Herschel-Bulkley fluid (its tau is solved by Newton steps
    from the previous step's: state), written once to a temporary file."""
    import tempfile

    with open(SCENE) as fh:
        text = fh.read()
    for old, new in (('rheology = "newtonian"', 'rheology = "herschel_bulkley"'),
                     ("viscosity = 1.0 ", "consistency = 1.0\nflow_index = 0.8\nyield_stress = 0.5 #"),
                     ('name = "invariance"', 'name = "invariance_hb"')):
        assert old in text
        text = text.replace(old, new, 1)
    path = os.path.join(tempfile.mkdtemp(prefix="parlbm-scene-"), "invariance_hb.toml")
    with open(path, "w") as fh:
        fh.write(text)
    return path


# Scenes whose components' state the in-process tests check (add a scene for each new
# component: particles, ...): scene, --set items, N (runs of 2N steps, checkpoint at N, an
# output step).
SCENES = {
    "fluid": (SCENE, ["time.end=0.04", "output.every=0.01"], 200),
    "rheology": (_hb_scene(), ["time.end=0.02", "output.every=0.01"], 100),
    "freesurface": (os.path.join(REPO, "tests", "scenes", "dambreak_small.toml"),
                    ["time.end=0.006", "output.every=0.003"], 60),
    "open_faces": (os.path.join(REPO, "tests", "scenes", "open_channel.toml"),
                   ["time.end=0.2", "output.every=0.1"], 100),
    "coupling": (os.path.join(REPO, "jobs", "scenes", "settling_sphere.toml"),
                 ["time.end=0.01", "output.every=0.005", "domain.gravity=[0.0, 0.0, -98.1]",
                  "time.characteristic_velocity=0.2"], 50),
}
# 400 steps, a snapshot and a series row every 100 steps (so 200 is an output step both ways).
SETS = ["time.end=0.04", "output.every=0.01"]
TIMING = {"wall_seconds", "mlups", "imbalance"}


def cli_sets(sets=SETS):
    return [a for s in sets for a in ("--set", s)]


# --------------------------------------------------------------------------- comparisons

def snapshots(out):
    d = os.path.join(out, "snapshots")
    return sorted(int(n[:8]) for n in os.listdir(d) if n.endswith(".h5"))


def assert_same_snapshots(ref, got, steps=None):
    """Every snapshot of `ref` (or `steps`) exists in `got` with bit-identical fields/attrs."""
    steps = snapshots(ref) if steps is None else steps
    assert snapshots(got) == snapshots(ref)
    for s in steps:
        with h5py.File(os.path.join(ref, "snapshots", f"{s:08d}.h5")) as a, \
                h5py.File(os.path.join(got, "snapshots", f"{s:08d}.h5")) as b:
            assert set(a["fields"]) == set(b["fields"])
            for k in a["fields"]:
                x, y = a["fields"][k][()], b["fields"][k][()]
                assert x.dtype == y.dtype and np.array_equal(x, y), f"snapshot {s}: field {k} differs"
            for k in a.attrs:
                assert np.array_equal(a.attrs[k], b.attrs[k]), f"snapshot {s}: attribute {k} differs"


def series_rows(out):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in read_series(os.path.join(out, "series.csv"))]


def assert_same_series(got, ref_before, ref_after=None, split=None):
    """Rows of `got` equal (as text: floats are written with repr) the rows of `ref_before`
    up to step `split` and those of `ref_after` after it (a straight run on the rank count
    that wrote them: sums over ranks round differently on other rank counts)."""
    rows = series_rows(got)
    ref = series_rows(ref_before)
    if ref_after is not None:
        ref = [r for r in ref if int(r["step"]) <= split] + \
              [r for r in series_rows(ref_after) if int(r["step"]) > split]
    assert [r["step"] for r in rows] == [r["step"] for r in ref]
    for a, b in zip(rows, ref):
        assert a == b, f"series row at step {a['step']} differs"


# --------------------------------------------------------------------------- CLI restarts

@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """Straight 400-step runs on 1, 2 and 3 ranks (run lazily)."""
    cache = {}

    def get(ranks):
        if ranks not in cache:
            out = str(tmp_path_factory.mktemp(f"straight{ranks}"))
            run_cli(["run", SCENE, "--out", out, "--quiet", *cli_sets()], ranks=ranks)
            cache[ranks] = out
        return cache[ranks]

    return get


@pytest.mark.parametrize("first,second", [(1, 1), (2, 2), (2, 3), (3, 1)], ids=["1-1", "2-2", "2-3", "3-1"])
def test_restart_is_exact(straight, tmp_path, first, second):
    out = str(tmp_path / "run")
    run_cli(["run", SCENE, "--out", out, "--quiet", "--steps", "200", *cli_sets()], ranks=first)
    assert [s for s, _, c in list_checkpoints(os.path.join(out, "checkpoints")) if c] == [200]
    p = run_cli(["run", SCENE, "--restart", os.path.join(out, "checkpoints"), *cli_sets()], ranks=second)
    assert f"restarted from {os.path.join(out, 'checkpoints', '00000200')} at step 200" in p.stdout
    assert_same_snapshots(straight(1), out)  # fields do not depend on the rank count
    assert_same_series(out, straight(first), straight(second), split=200)
    # The run continued the same directory: XDMF lists every snapshot, the end checkpoint exists.
    with open(os.path.join(out, "snapshots.xdmf")) as fh:
        assert fh.read().count("<Time ") == 5
    assert [s for s, _, c in list_checkpoints(os.path.join(out, "checkpoints")) if c] == [200, 400]


def test_restart_after_crash_drops_later_rows_and_snapshots(straight, tmp_path):
    """A run that went on past its last checkpoint (then crashed): the restart drops the
    series rows and snapshots after the checkpoint and rewrites them identically."""
    out = str(tmp_path / "run")
    run_cli(["run", SCENE, "--out", out, "--quiet", "--steps", "350", *cli_sets(SETS + ["output.checkpoint_every=0.02"])])
    assert 350 in snapshots(out)  # the final snapshot of that run: not one of the straight run's
    shutil.rmtree(os.path.join(out, "checkpoints", "00000350"))  # as if killed before the end checkpoint
    with open(os.path.join(out, "series.csv"), "a") as fh:  # a row of the lost future, altered
        fh.write("0.031,310" + ",1.0" * 15 + "\n")
    run_cli(["run", SCENE, "--restart", os.path.join(out, "checkpoints"), "--quiet", *cli_sets()])
    assert_same_snapshots(straight(1), out)
    assert_same_series(out, straight(1))
    assert not os.path.exists(os.path.join(out, "series.csv.restart"))


def test_restart_into_another_directory(straight, tmp_path):
    out, out2 = str(tmp_path / "a"), str(tmp_path / "b")
    run_cli(["run", SCENE, "--out", out, "--quiet", "--steps", "200", *cli_sets()])
    run_cli(["run", SCENE, "--out", out2, "--quiet", "--restart", os.path.join(out, "checkpoints", "00000200"),
             *cli_sets()])
    assert snapshots(out2) == [300, 400]
    for s in (300, 400):
        a = h5py.File(os.path.join(straight(1), "snapshots", f"{s:08d}.h5"))
        b = h5py.File(os.path.join(out2, "snapshots", f"{s:08d}.h5"))
        assert all(np.array_equal(a["fields"][k][()], b["fields"][k][()]) for k in a["fields"])
    assert_same_series(out2, straight(1))  # rows up to 200 copied from the first directory


def test_refuses_other_scene_and_incomplete(tmp_path):
    out = str(tmp_path / "run")
    run_cli(["run", SCENE, "--out", out, "--quiet", "--steps", "100", *cli_sets()])
    ck = os.path.join(out, "checkpoints", "00000100")
    p = run_cli(["run", SCENE, "--restart", ck, "--quiet", *cli_sets(SETS + ["fluid.viscosity=0.5"])],
                ranks=2, check=False, timeout=60)
    assert p.returncode == 5, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if "different scene" in ln]
    assert len(lines) == 1 and "fluid.viscosity = 1.0 in the checkpoint, 0.5 now" in lines[0], p.stderr
    assert "Traceback" not in p.stderr
    # Output, parallel and time.end may change.
    run_cli(["run", SCENE, "--restart", ck, "--quiet", "--steps", "1",
             *cli_sets(SETS + ["output.every=0.005", "parallel.grid=[1,1,2]", "time.end=0.05"])], ranks=2)
    os.remove(os.path.join(ck, "COMPLETE"))
    p = run_cli(["run", SCENE, "--restart", ck, "--quiet", *cli_sets()], check=False, timeout=60)
    assert p.returncode == 5 and "incomplete" in p.stderr and "Traceback" not in p.stderr, p.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    p = run_cli(["run", SCENE, "--restart", str(empty), "--quiet"], check=False, timeout=60)
    assert p.returncode == 5 and "no complete checkpoint" in p.stderr


def test_checkpoint_schedule_and_keep(tmp_path):
    out = str(tmp_path)
    run_cli(["run", SCENE, "--out", out, "--quiet", *cli_sets(SETS + ["output.checkpoint_every=0.005"])])
    root = os.path.join(out, "checkpoints")
    found = list_checkpoints(root)
    assert [(s, c) for s, _, c in found] == [(350, True), (400, True)]  # KEEP = 2, the end one included
    assert checkpoint.KEEP == 2
    assert not [n for n in os.listdir(root) if n.startswith(".")]
    with h5py.File(os.path.join(root, "00000400", "state.h5")) as f:
        assert f["fluid/f"].shape == (19, 48, 24, 24)
        assert f.attrs["step"] == 400 and f.attrs["ranks"] == 1
        assert json.loads(f.attrs["scene"])["name"] == "invariance"
        assert json.loads(f.attrs["schedules"])["checkpoint"]["interval"] == 0.005


# --------------------------------------------------------------------------- in-process registry

def build(comm, out, sets=SETS, scene=SCENE):
    return Run(load_scene(scene, sets), comm, str(out), progress=False)


def _copy(data):
    """A copy of a registry entry's data: an array, or a dict of columns (kind "particles")."""
    if isinstance(data, dict):
        return {c: np.array(v, copy=True) for c, v in data.items()}
    return np.array(data, copy=True)


def restart_in_process(comm, tmp_path, case="fluid", drop=None, monkeypatch=None):
    """Fields after 2N straight steps and after N + checkpoint + restart + N, with the
    state entry `drop` left out of the registry ("*": all of them)."""
    scene, sets, n = SCENES[case]
    ref = build(comm, tmp_path / "ref", sets, scene).run(2 * n)
    if drop is not None:
        orig_state, orig_load = Run.state, Run.load_state

        def state(self):
            return {k: v for k, v in orig_state(self).items() if drop not in ("*", k)}

        def load_state(self, st):
            full = orig_state(self)  # the freshly built run's own values for a dropped entry
            orig_load(self, {k: st.get(k, (kind, _copy(data))) for k, (kind, data) in full.items()})

        monkeypatch.setattr(Run, "state", state)
        monkeypatch.setattr(Run, "load_state", load_state)
    a = build(comm, tmp_path / "a", sets, scene).run(n)
    b = build(comm, tmp_path / "b", sets, scene)
    assert read_checkpoint(a.last_checkpoint[1], b) == n
    b.run(n)
    # the mass budgets too: what came in through open faces and through the coupling is
    # state that no field shows
    def budgets(run):
        row = run.diagnostics()
        return {k: np.array(row[k]) for k in ("boundary_mass_in", "coupling_mass_in") if k in row}

    return {**ref.fields(), **budgets(ref)}, {**b.fields(), **budgets(b)}


@pytest.mark.parametrize("case", list(SCENES))
def test_in_process_restart_is_exact(comm, tmp_path, case):
    ref, got = restart_in_process(comm, tmp_path, case)
    for k in ref:
        assert np.array_equal(ref[k], got[k]), k
    assert np.abs(ref["velocity"]).max() > 1e-3  # something happens in the scene


def _entries(case):
    scene, sets, _ = SCENES[case]
    return list(Run(load_scene(scene, sets), MPI.COMM_SELF, None, progress=False).state())


@pytest.mark.parametrize("case,entry", [(c, e) for c in SCENES for e in _entries(c)])
def test_a_forgotten_state_entry_is_detected(comm, tmp_path, monkeypatch, case, entry):
    """Each registry entry is needed: leave it out and the restart is no longer exact,
    which the exactness comparison sees (so it would see a forgotten component too)."""
    from parlbm.errors import InstabilityError

    try:
        ref, got = restart_in_process(comm, tmp_path, case, entry, monkeypatch)
    except InstabilityError:
        return  # blew up: detected as well
    assert any(not np.array_equal(ref[k], got[k]) for k in ref)


def test_schedule_state_survives_the_restart(comm, tmp_path):
    """The output schedules continue from their checkpointed state, not from a reset."""
    a = build(comm, tmp_path / "a").run(150)  # snapshot and series last fired at t = 0.01
    b = build(comm, tmp_path / "b")
    read_checkpoint(a.last_checkpoint[1], b)
    assert b._last_series[0] == 150 and b.sim.step == 150  # a ended with a series row
    b.run(1)
    assert b.schedules["snapshot"]._last == a.schedules["snapshot"]._last == pytest.approx(0.01)


def test_entries_must_match_on_load(comm, tmp_path, monkeypatch):
    a = build(comm, tmp_path / "a").run(10)
    orig = Run.state
    monkeypatch.setattr(Run, "state", lambda self: {**orig(self), "extra/x": ("global", np.arange(3))})
    b = build(comm, tmp_path / "b")
    with pytest.raises(CheckpointError, match=r"missing \['extra/x'\]"):
        read_checkpoint(a.last_checkpoint[1], b)


def _values(obj, prefix, depth, seen):
    """Numbers, number tuples and arrays reachable from obj through project objects."""
    out = {}
    for k, v in vars(obj).items():
        key = prefix + k
        if isinstance(v, np.ndarray):
            out[key] = v.copy()
        elif isinstance(v, (bool, int, float, np.number)) or v is None:
            out[key] = v
        elif isinstance(v, tuple) and all(isinstance(x, (int, float, np.number)) for x in v):
            out[key] = v
        elif depth > 0 and type(v).__module__.split(".")[0] in ("parlbm", "decomposition") \
                and id(v) not in seen:
            seen.add(id(v))
            out.update(_values(v, key + ".", depth - 1, seen))
    return out


def uncovered_changes(run, steps=7):
    """Attributes changed by `steps` steps that neither COVERAGE nor the owning class's
    CHECKPOINT_COVERAGE lists."""
    before = _values(run, "", 2, set())
    run.run(steps)
    after = _values(run, "", 2, set())
    changed = sorted(k for k in set(before) | set(after)
                     if k not in before or k not in after or not np.array_equal(before[k], after[k]))
    missing = []
    for key in changed:
        owner_path, _, attr = key.rpartition(".")
        owner = run
        for part in filter(None, owner_path.split(".")):
            owner = getattr(owner, part)
        declared = getattr(type(owner), "CHECKPOINT_COVERAGE", {})
        if key not in COVERAGE and attr not in declared:
            missing.append(key)
    return changed, missing


@pytest.mark.parametrize("case", list(SCENES))
def test_every_changing_attribute_is_covered(comm, tmp_path, case):
    scene, sets, _ = SCENES[case]
    run = build(comm, tmp_path, sets + ["output.checkpoint_every=0.0005"], scene)
    run.run(3)
    changed, missing = uncovered_changes(run, 20)
    assert "fluid.F" in changed and "sim.step" in changed
    assert missing == [], f"attributes changed by a step but not checkpointed nor listed as derived: {missing}"


def test_coverage_check_catches_new_state(comm, tmp_path, monkeypatch):
    """The coverage test fails for a new component with an unlisted attribute that changes."""
    run = build(comm, tmp_path)

    class Mass:  # stands in for a component such as the free surface
        __module__ = "parlbm.fake"

        def __init__(self):
            self.mass = np.zeros(4)

    run.extra = Mass()
    advance = run.sim.advance

    def step():
        advance()
        run.extra.mass += 1.0

    run.sim.advance = step
    _, missing = uncovered_changes(run, 2)
    assert missing == ["extra.mass"]
    Mass.CHECKPOINT_COVERAGE = {"mass": "state extra/mass"}
    _, missing = uncovered_changes(run, 2)
    assert missing == []


class _Extra:
    """A fake component with global and particle state (what DEM will register)."""

    def __init__(self, rank=0, size=1):
        ids = np.arange(rank, 10, size, dtype=np.int64)[::-1]  # unsorted, split over ranks
        self.ids, self.x = ids, np.stack([ids * 0.5, ids + 0.25, -ids], axis=1)
        self.hist = (np.arange(len(ids) * 6).reshape(len(ids), 2, 3) + ids[:, None, None]).astype(np.float32)
        self.rng = np.array([1, 2, 3, 2**63 + 5], dtype=np.uint64)


def test_global_and_particle_entries_round_trip(comm, tmp_path, monkeypatch):
    orig_state, orig_load = Run.state, Run.load_state
    loaded = {}

    def state(self):
        e = self.extra
        return {**orig_state(self), "dem/rng": ("global", e.rng),
                "dem/particles": ("particles", {"id": e.ids, "position": e.x, "history": e.hist})}

    def load_state(self, st):
        orig_load(self, st)
        loaded.update(st)

    monkeypatch.setattr(Run, "state", state)
    monkeypatch.setattr(Run, "load_state", load_state)
    a = build(comm, tmp_path / "a")
    a.extra = _Extra()
    a.run(5)
    b = build(comm, tmp_path / "b")
    b.extra = _Extra()
    read_checkpoint(a.last_checkpoint[1], b)
    assert loaded["dem/rng"][0] == "global" and np.array_equal(loaded["dem/rng"][1], a.extra.rng)
    assert loaded["dem/rng"][1].dtype == np.uint64
    kind, parts = loaded["dem/particles"]
    order = np.argsort(a.extra.ids)
    assert kind == "particles" and np.array_equal(parts["id"], np.arange(10))
    assert np.array_equal(parts["position"], a.extra.x[order])
    assert parts["history"].dtype == np.float32 and np.array_equal(parts["history"], a.extra.hist[order])


def test_invalid_entries_are_refused(comm, tmp_path, monkeypatch):
    run = build(comm, tmp_path)
    monkeypatch.setattr(Run, "state", lambda self: {"x": ("field", np.zeros((3, 2, 2)))})
    with pytest.raises(CheckpointError, match="does not end in the interior shape"):
        write_checkpoint(run)
    monkeypatch.setattr(Run, "state", lambda self: {"x": ("particles", {"pos": np.zeros(3)})})
    with pytest.raises(CheckpointError, match="integer 'id' column"):
        write_checkpoint(run)
    monkeypatch.setattr(Run, "state", lambda self: {"x": ("blob", 1)})
    with pytest.raises(CheckpointError, match="unknown kind"):
        write_checkpoint(run)
    assert list_checkpoints(tmp_path / "checkpoints") == []


def test_scene_differences():
    a = load_scene(SCENE, SETS).raw
    b = load_scene(SCENE, SETS + ["time.end=1.0", "output.every=0.002", "parallel.grid=[1,1,1]"]).raw
    assert checkpoint.scene_differences(a, b) == []
    c = load_scene(SCENE, SETS + ["domain.gravity=[0.0, 0.0, -9.81]", "numerics.precision='float32'"]).raw
    assert [k for k, _, _ in checkpoint.scene_differences(a, c)] == ["domain.gravity", "numerics.precision"]


# --------------------------------------------------------------------------- crash safety and faults

def _spawn(args, ranks, env=None, **kw):
    cmd = [sys.executable, "-m", "parlbm", *args]
    if ranks > 1:
        cmd = [MPIEXEC, "-n", str(ranks), *cmd]
    e = dict(os.environ, NUMBA_NUM_THREADS="1", **(env or {}))
    return subprocess.Popen(cmd, cwd=REPO, env=e, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, **kw)


def _loadable(path):
    """A checkpoint folder is complete and its state file reads fully (serial h5py)."""
    assert checkpoint.is_complete(path)
    with h5py.File(os.path.join(path, "state.h5"), "r") as f:
        f_ = f["fluid/f"][()]
        assert f_.shape == (19, 48, 24, 24) and np.isfinite(f_).all()
        return int(f.attrs["step"])


def test_sigkill_while_writing_keeps_previous_checkpoint(straight, tmp_path):
    """Kill a 2-rank run with SIGKILL at random moments, 8 times: odd trials at a random
    time, even ones a random 0-5 ms after a checkpoint's temporary folder appears (so the
    kill lands while it is written, renamed or the old one pruned; with 0-15 ms a fast
    minute of the machine let the writes end before half of those kills).  Checkpoints come every
    5 steps.  The newest complete one always loads, every restart makes progress, and the
    last restart finishes with the straight run's results."""
    rng = random.Random(6)
    out = str(tmp_path / "run")
    root = os.path.join(out, "checkpoints")
    args = ["run", SCENE, "--out", out, "--quiet", *cli_sets(SETS + ["output.checkpoint_every=0.0005"])]
    during = 0
    last_step = 0
    for trial in range(8):
        restart = ["--restart", root] if trial else []
        p = _spawn(args + restart, 2)
        t0 = time.monotonic()
        try:
            while not any(c and s > last_step for s, _, c in list_checkpoints(root)):
                assert p.poll() is None, p.communicate()
                assert time.monotonic() - t0 < 60
                time.sleep(0.005)
            if trial % 2:
                time.sleep(rng.uniform(0.0, 0.1))
            else:
                newest = max(s for s, _, c in list_checkpoints(root) if c)
                while not any(n.endswith(".tmp") and int(n[1:9]) > newest for n in os.listdir(root)):
                    assert p.poll() is None, p.communicate()
                    assert time.monotonic() - t0 < 60
                    time.sleep(0.0005)
                time.sleep(rng.uniform(0.0, 0.005))
            during += any(n.startswith(".") for n in os.listdir(root))
        finally:
            os.killpg(p.pid, signal.SIGKILL)
            p.communicate()
        done = [(s, pth) for s, pth, c in list_checkpoints(root) if c]
        assert done, f"trial {trial}: no complete checkpoint left"
        assert _loadable(done[-1][1]) == done[-1][0]
        assert done[-1][0] > last_step  # progress: the restart continued from the previous one
        last_step = done[-1][0]
    assert during >= 3, f"only {during} of 8 kills came while a checkpoint was being written"
    run_cli(["run", SCENE, "--restart", root, "--quiet", *cli_sets(SETS + ["output.checkpoint_every=0.0005"])],
            ranks=2)
    assert_same_snapshots(straight(1), out)


# `python -m parlbm` with a file-size limit set after MPI started (MPICH's UCX start-up
# needs large shared-memory files).
LIMITED = ("import resource, runpy, sys; from mpi4py import MPI; "
           "n = int(sys.argv.pop(1)); resource.setrlimit(resource.RLIMIT_FSIZE, (n, n)); "
           "sys.argv[0] = 'parlbm'; runpy.run_module('parlbm', run_name='__main__')")


def test_io_error_ends_job_and_keeps_last_checkpoint(straight, tmp_path):
    """A file-size limit (EFBIG, like a full disk) hits the checkpoint (4 MB) but not the
    snapshots (1.3 MB): the 2-rank job ends promptly with one message, the checkpoint
    before stays complete and a restart from it is exact."""
    out = str(tmp_path / "run")
    run_cli(["run", SCENE, "--out", out, "--quiet", "--steps", "200", *cli_sets()], ranks=2)
    cmd = [MPIEXEC, "-n", "2", sys.executable, "-c", LIMITED, "3000000", "run", SCENE, "--quiet",
           "--restart", os.path.join(out, "checkpoints"), *cli_sets(SETS + ["output.checkpoint_every=0.01"])]
    t = time.monotonic()
    p = subprocess.run(cmd, cwd=REPO, env=dict(os.environ, NUMBA_NUM_THREADS="1"), capture_output=True,
                       text=True, timeout=60)
    assert time.monotonic() - t < 30
    assert p.returncode == 5, (p.returncode, p.stderr[-2000:])
    msg = [ln for ln in p.stderr.splitlines() if "checkpoint" in ln and "failed" in ln]
    assert msg and "00000300 failed" in msg[0] and ("File too large" in msg[0] or "rror" in msg[0]), p.stderr
    assert "Traceback" not in p.stderr
    done = [s for s, _, c in list_checkpoints(os.path.join(out, "checkpoints")) if c]
    assert done == [200]
    assert _loadable(os.path.join(out, "checkpoints", "00000200")) == 200
    run_cli(["run", SCENE, "--restart", os.path.join(out, "checkpoints"), "--quiet", *cli_sets()], ranks=2)
    assert_same_snapshots(straight(1), out)


@pytest.mark.parametrize("where", ["open", "h5"])
def test_io_error_on_one_rank(tmp_path, where):
    """An I/O error on rank 1 only (injected) ends the 2-rank job promptly with its message."""
    out = str(tmp_path / "run")
    t = time.monotonic()
    p = run_cli(["run", SCENE, "--out", out, "--quiet", *cli_sets(SETS + ["output.checkpoint_every=0.01"])],
                ranks=2, check=False, timeout=60, env={"PARLBM_CHECKPOINT_FAULT": f"1:{where}:200"})
    assert time.monotonic() - t < 30
    assert p.returncode == 5, (p.returncode, p.stderr[-2000:])
    assert "rank 1: OSError: [Errno 28] No space left on device" in p.stderr
    done = [s for s, _, c in list_checkpoints(os.path.join(out, "checkpoints")) if c]
    assert done == [100]
    assert _loadable(os.path.join(out, "checkpoints", "00000100")) == 100


def test_unwritable_checkpoint_directory(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "checkpoints").write_text("not a directory")
    p = run_cli(["run", SCENE, "--out", str(out), "--quiet", "--steps", "20", *cli_sets()], ranks=2,
                check=False, timeout=60)
    assert p.returncode == 5, p.stderr
    assert "checkpoint" in p.stderr and "failed" in p.stderr and "Traceback" not in p.stderr
