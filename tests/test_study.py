"""`parlbm study`: speed against accuracy.

The Poiseuille study (tests/scenes/poiseuille.toml) refines dx from 5 to 45 cells across the
channel with dt ~ dx^2, so tau = 1.1 stays fixed (BGK, half-way bounce-back; BGK's magic tau
for bounce-back is 0.933). The only error is then the wall's slip, (16 (tau - 1/2)^2 - 3) /
(3 N^2) of the centre-line speed: 3.68%, 0.409%, 0.0454% (measured), an observed order of 2.00.
The dam-break study checks the CSV, the plot, the recommendation, a refused value as a row
and that a second invocation runs nothing.
"""
import csv
import json

import pytest

from mpirun import run_cli
from parlbm.study import Metric, parse_tolerance, richardson, split_values

POISEUILLE = "tests/scenes/poiseuille.toml"
DAMBREAK = "tests/scenes/dambreak_small.toml"
U_CENTRE = 0.15 * 0.0135**2 / (8 * 2e-4)  # g h^2 / (8 nu), m/s
RESOLUTIONS = ["--vary", "domain.dx=0.0027,0.0009,0.0003", "--vary", "time.dt=7.29e-3,8.1e-4,9e-5", "--zip"]
ENV = {"NUMBA_NUM_THREADS": "1"}


def _rows(out):
    with open(out / "study.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def test_poiseuille_bgk_converges_at_second_order(tmp_path):
    out = tmp_path / "poiseuille"
    p = run_cli(["study", POISEUILLE, *RESOLUTIONS, "--metric", "max_velocity:final", "--reference", repr(U_CENTRE),
                 "--tolerance", "1%", "--out", str(out)], timeout=240, env=ENV)
    rows = _rows(out)
    assert [r["status"] for r in rows] == ["ok"] * 3, p.stdout
    err = [float(r["error_estimate"]) for r in rows]
    # measured 3.68%, 0.409%, 0.0454% (the slip of BGK's bounce-back wall at tau = 1.1)
    for e, measured in zip(err, (0.0368, 0.00409, 0.000454)):
        assert e == pytest.approx(measured, rel=0.03)
    orders = [float(r["observed_order"]) for r in rows[:2]]
    assert rows[2]["observed_order"] == ""  # the finest has no finer run
    for q in orders:
        assert abs(q - 2.0) <= 0.3, orders
    assert all(r["error_method"].startswith("reference value") for r in rows)
    assert [int(r["recommended"]) for r in rows] == [0, 1, 0]  # the cheapest within 1%: 15 cells
    assert "recommended: domain.dx=0.0009 time.dt=8.1e-4" in p.stdout
    assert (out / "study.png").stat().st_size > 10_000
    for r in rows:
        assert float(r["wall_seconds"]) > 0 and float(r["core_seconds"]) > 0 and float(r["peak_memory_mb"]) > 50
    assert [int(r["steps"]) for r in rows] == [206, 1852, 16667]

    # the same runs without the exact value: Richardson extrapolation with the observed order
    p = run_cli(["study", POISEUILLE, *RESOLUTIONS, "--metric", "max_velocity", "--out", str(out)],
                timeout=60, env=ENV)
    assert "0 run(s) made, 3 reused" in p.stdout
    rows = _rows(out)
    assert all(r["error_method"].startswith("richardson") for r in rows)
    assert abs(float(rows[0]["observed_order"]) - 2.0) <= 0.3
    fstar = float(rows[0]["error_method"].split("extrapolated ")[1].rstrip(")"))
    assert fstar == pytest.approx(U_CENTRE, rel=1e-4)

    # a field measure of the last snapshot: the largest x velocity is the centre line's
    p = run_cli(["study", POISEUILLE, *RESOLUTIONS, "--metric", "field:velocity.x:max", "--reference", repr(U_CENTRE),
                 "--out", str(out)], timeout=60, env=ENV)
    assert "0 run(s) made, 3 reused" in p.stdout
    assert [float(r["error_estimate"]) for r in _rows(out)] == pytest.approx(err, rel=1e-6)


def test_dambreak_study_csv_plot_recommendation_failures_and_resume(tmp_path):
    out = tmp_path / "dambreak"
    args = ["study", DAMBREAK, "--vary", "domain.dx=0.002,0.0015,0.001", "--set", "time.end=0.01",
            "--metric", "front_position_x:final", "--tolerance", "10%", "--out", str(out)]
    p = run_cli(args, timeout=240, env=ENV)
    rows = _rows(out)
    assert [r["value"] for r in rows] == ["0.002", "0.0015", "0.001"]
    assert [r["status"] for r in rows] == ["ok", "refused", "ok"], p.stdout
    bad = rows[1]
    assert bad["exit_code"] == "2" and "not a whole number of cells of dx = 0.0015" in bad["reason"]
    assert bad["metric"] == "" and bad["error_estimate"] == ""
    # two resolutions: no Richardson, errors against the finest run (#2, its own error 0)
    assert rows[2]["error_method"] == "against the finest run #2" and float(rows[2]["error_estimate"]) == 0.0
    assert float(rows[0]["metric"]) == pytest.approx(0.016) and float(rows[2]["metric"]) == pytest.approx(0.017)
    assert float(rows[0]["error_estimate"]) == pytest.approx(1 / 17)  # the front is one cell behind
    assert sum(int(r["recommended"]) for r in rows) == 1 and "recommended: domain.dx=" in p.stdout
    assert (out / "study.png").stat().st_size > 10_000
    assert "run #1 (domain.dx=0.0015): exit code 2" in (out / "study.txt").read_text()

    markers = sorted(out.glob("runs/*/study-run.json"))
    assert len(markers) == 3
    stamps = [m.stat().st_mtime_ns for m in markers]
    p = run_cli(args, timeout=60, env=ENV)
    assert "0 run(s) made, 3 reused" in p.stdout
    assert [m.stat().st_mtime_ns for m in markers] == stamps
    assert [r["status"] for r in _rows(out)] == ["ok", "refused", "ok"]


def test_bad_study_input_is_refused_with_exit_code_2(tmp_path):
    cases = [
        (["--vary", "domain.dx"], "expected KEY=V1,V2"),
        (["--vary", "domain.dx=0.002", "--metric", "front_position_x:median"], "reducer must be"),
        (["--vary", "domain.dx=0.002", "--tolerance", "five"], "--tolerance five"),
        (["--vary", "domain.dx=0.002,0.001", "--vary", "time.dt=1e-5", "--zip"], "same number of values"),
        (["--vary", "domain.dx=0.002", "--set", "domain.dx=0.001"], "both varied and --set"),
        (["--vary", "fluid.viscosity=0.1", "--set", "time.end=-1"], "time.end = -1"),
    ]
    for extra, message in cases:
        p = run_cli(["study", DAMBREAK, *extra, "--out", str(tmp_path / "bad")], timeout=60, env=ENV, check=False)
        assert p.returncode == 2 and message in p.stderr, (extra, p.returncode, p.stderr)
    assert not list(tmp_path.glob("bad/runs/*"))  # refused before any run


def test_a_metric_column_that_does_not_exist_stops_the_study(tmp_path):
    p = run_cli(["study", POISEUILLE, "--vary", "domain.dx=0.0027", "--metric", "no_such_column",
                 "--out", str(tmp_path)], timeout=120, env=ENV, check=False)
    assert p.returncode == 2 and "series.csv has no column 'no_such_column'" in p.stderr, p.stderr


def test_richardson_recovers_order_and_limit_for_uneven_ratios():
    for p_true in (1.0, 2.0, 3.0):
        h = [0.3, 0.13, 0.05]
        f = [1.5 + 0.7 * x**p_true for x in h]
        p, fstar = richardson(h, f)
        assert p == pytest.approx(p_true, rel=1e-9) and fstar == pytest.approx(1.5, rel=1e-9)
    assert richardson([0.3, 0.2, 0.1], [1.0, 1.1, 1.0]) is None  # oscillating: no order


def test_metric_and_value_parsing(tmp_path):
    assert split_values('0.1,[1, 2],"a,b", trt') == ["0.1", "[1, 2]", '"a,b"', "trt"]
    assert parse_tolerance("5%") == pytest.approx(0.05) and parse_tolerance("0.02") == 0.02
    (tmp_path / "series.csv").write_text("time,step,x\n0.0,0,1.0\n1.0,10,3.0\n2.0,20,2.0\n")
    assert Metric.parse("x").measure(tmp_path) == 2.0
    assert Metric.parse("x:max").measure(tmp_path) == 3.0
    assert Metric.parse("x:mean").measure(tmp_path) == 2.0
    assert Metric.parse("x:at=0.25").measure(tmp_path) == pytest.approx(1.5)
    with pytest.raises(ValueError, match="outside the series"):
        Metric.parse("x:at=3").measure(tmp_path)
    m = Metric.parse("field:velocity.x:mean")
    assert (m.field, m.component, m.reducer) == ("velocity", 0, "mean")


def test_two_ranks_give_the_one_rank_metric_and_a_timeout_is_a_row(tmp_path):
    """--ranks 2 runs under mpiexec (results do not depend on the rank count: the same bits);
    a run over --timeout is killed and becomes a row that a resumed study runs again."""
    coarse = ["--vary", "domain.dx=0.0027", "--set", "time.dt=7.29e-3", "--metric", "max_velocity"]
    env = dict(ENV, MPIEXEC_TIMEOUT="120")
    run_cli(["study", POISEUILLE, *coarse, "--out", str(tmp_path / "one")], timeout=120, env=env)
    run_cli(["study", POISEUILLE, *coarse, "--ranks", "2", "--out", str(tmp_path / "two")], timeout=180, env=env)
    one, two = _rows(tmp_path / "one")[0], _rows(tmp_path / "two")[0]
    assert two["status"] == "ok" and two["metric"] == one["metric"]
    assert json.loads(next((tmp_path / "two").glob("runs/*/run.json")).read_text())["ranks"] == 2
    slow = ["--vary", "domain.dx=0.0003", "--set", "time.dt=9e-5", "--timeout", "0.5"]
    p = run_cli(["study", POISEUILLE, *slow, "--out", str(tmp_path / "slow")], timeout=60, env=env)
    row = _rows(tmp_path / "slow")[0]
    assert row["status"] == "timeout" and "timed out after 0.5 s" in row["reason"], p.stdout
    assert "no run gave the metric" in p.stdout
    p = run_cli(["study", POISEUILLE, *slow, "--out", str(tmp_path / "slow")], timeout=60, env=env)
    assert "1 run(s) made, 0 reused" in p.stdout  # a time-out is tried again
