"""`parlbm check` through the real command line, and main_check in process."""
import subprocess
import sys
from pathlib import Path

import pytest

from parlbm.check import main_check
from parlbm.errors import StabilityError

ROOT = Path(__file__).resolve().parents[1]
SCENES = Path(__file__).parent / "scenes"


def check(path, *sets):
    args = [sys.executable, "-m", "parlbm", "check", str(path)]
    for s in sets:
        args += ["--set", s]
    return subprocess.run(args, capture_output=True, text=True, cwd=ROOT, timeout=120)


def test_stable_fixture():
    r = check(SCENES / "stable.toml")
    assert r.returncode == 0, r.stderr
    assert "verdict: stable\n" in r.stdout and "warning" not in r.stdout


def test_near_limit_fixture_warns():
    r = check(SCENES / "near_limit.toml")
    assert r.returncode == 0, r.stderr
    assert "warning: tau = 0.504284 is close to the stable limit 0.5 + 1e-3 for BGK" in r.stdout
    assert "verdict: stable, with warnings" in r.stdout


def test_unstable_fixture_exit_3():
    r = check(SCENES / "unstable.toml")
    assert r.returncode == 3
    msg = "tau = 0.500043 is below the stable limit 0.5 + 1e-3 for BGK"
    assert msg in r.stderr and f"error: {msg}" in r.stdout and "verdict: UNSTABLE" in r.stdout


def test_bad_override_exit_2_one_line():
    r = check(SCENES / "stable.toml", "fluid.viscosity=-1")
    assert r.returncode == 2
    assert r.stderr.splitlines() == ["scene error: fluid.viscosity = -1: must be > 0"]
    r = check(SCENES / "stable.toml", "domain.dx=0.0.1")
    assert r.returncode == 2
    assert r.stderr.splitlines() == ["scene error: --set domain.dx=0.0.1: value is not valid TOML"]


def test_demo_channel_is_stable(capsys):
    assert main_check(ROOT / "jobs" / "scenes" / "demo_channel.toml", []) == 0
    out = capsys.readouterr().out
    for row in ["cells per axis          40 x 20 x 20", "total cells             16,000", "tau                     0.8",
                "lattice viscosity       0.1", "lattice Mach            0.0866", "steps to time.end       300",
                "memory estimate (MB)", "gravity (lattice)       [9.81e-05, 0, 0]", "verdict: stable"]:
        assert row in out


def test_override_makes_unstable_in_process(capsys):
    with pytest.raises(StabilityError, match=r"^lattice Mach 0.52 exceeds the limit 0.35"):
        main_check(SCENES / "stable.toml", ["time.dt=0.0015", "time.characteristic_velocity=1.0"])
    assert "verdict: UNSTABLE" in capsys.readouterr().out


def test_check_refuses_what_run_refuses(tmp_path):
    """A scene that `run` cannot run (here neither [fluid] nor [particles]) gets the same
    refusal from `check`, not "verdict: stable": exit 2 and the same one-line message."""
    scene = tmp_path / "empty.toml"
    scene.write_text('name = "empty"\n[domain]\nsize = [0.01, 0.01, 0.01]\ndx = 0.001\n'
                     '[time]\nend = 0.01\ndt = 0.001\n')
    c = check(scene)
    r = subprocess.run([sys.executable, "-m", "parlbm", "run", str(scene), "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert c.returncode == r.returncode == 2, (c.stdout, c.stderr, r.stderr)
    assert "verdict: stable" not in c.stdout
    msg = "the scene has neither [fluid] nor [particles]: nothing to simulate"
    assert msg in c.stderr and msg in r.stderr
