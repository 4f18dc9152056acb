"""Where the time went: each run ends with a table of wall seconds per piece of its time step
(max and mean over ranks), printed and kept in run.json (parlbm.timing)."""
import json
import os

from mpirun import REPO, run_cli


def pieces(out):
    with open(os.path.join(out, "run.json")) as fh:
        t = json.load(fh)["time_per_step_piece"]
    return t, {p["name"]: p for p in t["pieces"]}


def test_free_surface_run_reports_its_pieces(tmp_path):
    out = str(tmp_path / "fs")
    p = run_cli(["run", os.path.join(REPO, "tests", "scenes", "dambreak_small.toml"), "--out", out, "--steps", "30"],
                ranks=2)
    assert "where the time went" in p.stdout
    t, by = pieces(out)
    assert t["steps"] == 30 and t["ranks"] == 2
    for name in ("fluid: stream-collide", "fluid: halo exchange, wall links", "free surface: interface exchange",
                 "free surface: conversions", "output, diagnostics, checkpoints"):
        assert by[name]["seconds_max"] >= by[name]["seconds_mean"] > 0, name
    assert abs(sum(p["share"] for p in t["pieces"]) - 1) < 1e-9
    assert "rheology: tau halo exchange" not in by  # a newtonian scene pays nothing for it


def test_dry_granular_run_reports_dem_pieces(tmp_path):
    out = str(tmp_path / "dem")
    run_cli(["run", os.path.join(REPO, "jobs", "scenes", "granular_settling.toml"), "--out", out, "--steps", "20",
             "--quiet"])
    _, by = pieces(out)
    assert {"dem: neighbour", "dem: forces", "dem: integration"} <= set(by)
    assert not any(n.startswith("fluid") for n in by)
