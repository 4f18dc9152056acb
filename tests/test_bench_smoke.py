"""The benchmarks that the README's tables come from still run and give sane output:
`parlbm bench --quick` (fluid MLUPS) and `parlbm.bench_dem` (DEM particle-steps per second),
on small sizes. Speed itself is measured by the benchmarks, never asserted here."""
import json
import math
import subprocess
import sys

from mpirun import REPO


def run(args, timeout=300):
    p = subprocess.run([sys.executable, "-m", *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    return p


def positive(x):
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def test_bench_quick_output_is_sane(tmp_path):
    out = tmp_path / "bench.json"
    p = run(["parlbm", "bench", "--quick", "--json", str(out)])
    d = json.loads(out.read_text())
    assert set(d) >= {"machine", "cases", "bandwidth_gbs", "summary"}
    assert d["machine"]["cores"] >= 1
    assert d["bandwidth_gbs"] and all(positive(v) for v in d["bandwidth_gbs"].values())
    names = {c["case"] for c in d["cases"]}
    assert {"periodic", "walled", "tank3d", "dambreak3d"} <= names
    for c in d["cases"]:
        for key in ("mlups", "seconds_per_step", "active_cells", "bytes_per_cell", "roofline_fraction"):
            assert positive(c[key]), (c["case"], key, c[key])
        assert c["ranks"] >= 1 and c["threads"] >= 1
        assert c["roofline_fraction"] < 2  # a fraction of the measured bandwidth's limit
        # a ratio of two timings (noise on a loaded machine moves it either side of 1)
        assert positive(c["full_step_vs_bare_kernel"]) and positive(c["bare_kernel_seconds_per_step"]), c
    mem = {r["features"]: r for r in d["memory"]}
    assert list(mem) == ["fluid", "fluid + free surface", "fluid + rheology + free surface",
                         "particles (dry granular)", "fluid + particles (coupled)"]
    # the populations alone are 2 x 19 x 8 bytes per cell in float64
    assert all(r["bytes_per_cell"]["fluid"] > 2 * 19 * 8 for r in d["memory"][:3])
    assert set(mem["fluid"]["bytes_per_cell"]) == {"fluid"}  # a full box allocates no free surface
    assert mem["fluid + rheology + free surface"]["bytes_per_cell"]["rheology"] >= 8
    assert positive(mem["particles (dry granular)"]["bytes_per_particle"])
    assert mem["fluid + particles (coupled)"]["bytes_per_cell"]["coupling"] >= 21  # ids, stamps, densities
    assert d["summary"] and all(positive(v) for v in d["summary"].values())
    assert "MLUPS" in p.stdout and "periodic" in p.stdout


def test_bench_dem_output_is_sane(tmp_path):
    out = tmp_path / "dem.json"
    run(["parlbm.bench_dem", "--sizes", "400", "--steps", "5", "--ranks", "1", "2", "--out", str(out)])
    d = json.loads(out.read_text())
    assert d["benchmark"] == "dem" and len(d["results"]) == 2
    for r in d["results"]:
        assert r["particles"] >= 400 * 0.9
        assert positive(r["particle_steps_per_second"]) and positive(r["particle_steps_per_cpu_second"])
        shares = r["share"]
        assert set(shares) >= {"neighbour", "forces", "integration", "communication"}
        assert all(0 <= v <= 1 for v in shares.values()) and abs(sum(shares.values()) - 1) < 0.05
    assert [r["ranks"] for r in d["results"]] == [1, 2]


def test_bench_balance_setting(monkeypatch):
    """`parlbm bench --balance TABLE` reaches the balanced case's workers through the
    environment; without it the case runs at the default threshold."""
    from parlbm import bench

    monkeypatch.delenv("PARLBM_BENCH_BALANCE", raising=False)
    assert bench.balance_setting() == bench.BALANCE == "{ every = 100, threshold = 1.15 }"
    monkeypatch.setenv("PARLBM_BENCH_BALANCE", "{ every = 50, threshold = 1.05 }")
    assert bench.balance_setting() == "{ every = 50, threshold = 1.05 }"
