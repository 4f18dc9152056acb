"""Clock, schedules, stability refusal and the instability stop."""
import os

import pytest

from mpirun import REPO, run_cli
from parlbm.simulation import Schedule, Simulation


class FakeComm:
    def Get_rank(self):
        return 0

    def Get_size(self):
        return 1


def test_schedules_fire_when_due():
    calls = {"steps": [], "time": []}
    sim = Simulation(FakeComm(), dt=0.03, advance=lambda: None, stop_step=20, progress=False)
    sim.add_callback(Schedule.every_steps(5), lambda s: calls["steps"].append(s.step))
    sim.add_callback(Schedule.every_time(0.1), lambda s: calls["time"].append(s.step))
    sim.run()
    assert calls["steps"] == [5, 10, 15, 20]
    # t = 0.03 k: first steps at or past 0.1, 0.2, ..., 0.6 (0.3 and 0.6 are hit exactly)
    assert calls["time"] == [4, 7, 10, 14, 17, 20]


def test_wall_schedule(monkeypatch):
    import parlbm.simulation as m

    clock = [0.0]
    monkeypatch.setattr(m._time, "perf_counter", lambda: clock[0])
    fired = []

    def advance():
        clock[0] += 0.4

    sim = Simulation(FakeComm(), dt=1.0, advance=advance, stop_step=10, progress=False)
    sim.add_callback(Schedule.every_wall(1.0), lambda s: fired.append(s.step))
    sim.run()
    assert fired == [3, 6, 9]


def test_bad_interval():
    with pytest.raises(ValueError):
        Schedule.every_time(0.0)


def test_run_refuses_unstable_scene(tmp_path):
    scene = os.path.join(REPO, "tests", "scenes", "unstable.toml")
    p = run_cli(["run", scene, "--out", str(tmp_path), "--quiet"], check=False)
    assert p.returncode == 3
    assert "tau = 0.500043 is below the stable limit 0.5 + 1e-3 for BGK" in p.stderr


def test_lid_velocity_above_mach_limit_is_refused(tmp_path):
    scene = os.path.join(REPO, "tests", "scenes", "invariance.toml")
    p = run_cli(["check", scene, "--set", "boundary.z_max={type=\"velocity\", value=[30.0, 0, 0]}"], check=False)
    assert p.returncode == 3
    assert "boundary.z_max: wall velocity 30 m/s is lattice Mach 5.2" in p.stderr


def test_instability_stops_with_cell_and_values(tmp_path):
    """Free fall in a fully periodic box accelerates without bound: the run stops at the
    first check past |u| = 0.4 with the step, the cell, its position and its values."""
    scene = os.path.join(REPO, "tests", "scenes", "invariance.toml")
    p = run_cli(["run", scene, "--out", str(tmp_path), "--quiet", "--set", "domain.periodic=[true,true,true]",
                 "--set", "boundary={}", "--set", "obstacle=[]", "--set", "domain.gravity=[0.0,0.0,-60.0]",
                 "--set", "time.end=1.0"], check=False)
    assert p.returncode == 4, p.stderr
    line = [x for x in p.stderr.splitlines() if "instability" in x][0]
    assert line.startswith("instability at step 700 (t = 0.07 s): cell (0, 0, 0) at (0.0005, 0.0005, 0.0005) m")
    assert "|u| = 0.4203 (lattice; limit 0.4)" in line  # g dt = 0.006 per step: 0.42 at step 700


def test_progress_lines_first_step_every_5_percent_and_wall_time(capsys):
    """A line after the first step, every 5% of the steps, every progress_every wall seconds
    and at the end; the compile hook runs once, before the first step, and its follow-up gets
    the first step's time; the ETA leaves the first step out (it compiles the kernels)."""
    import time

    calls = []

    def before():
        calls.append("before")
        return lambda seconds: calls.append(("after", seconds))

    def advance():
        time.sleep(0.2 if not calls[1:] else 0.0)  # a slow first step (a compile)

    sim = Simulation(FakeComm(), dt=0.1, advance=advance, stop_step=200, cells=1000, before_first=before)
    sim.run()
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("step ")]
    steps = [int(ln.split()[1].split("/")[0]) for ln in lines]
    assert steps == [1] + list(range(10, 201, 10))
    assert calls[0] == "before" and calls[1][0] == "after" and calls[1][1] >= 0.2 and len(calls) == 2
    assert "ETA ?" in lines[0] and "MLUPS" in lines[0]
    assert lines[-1].endswith("ETA 0m00s")
    # wall-time lines: steps of 0.01 s and progress_every = 0.025 s give a line every 3 steps,
    # more than the 20 lines of the 5% rule
    sim = Simulation(FakeComm(), dt=0.1, advance=lambda: time.sleep(0.01), stop_step=100, cells=10,
                     progress_every=0.025, unit="particle-steps/s")
    sim.run()
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("step ")]
    assert len(lines) > 30 and "particle-steps/s" in lines[-1]
