"""A free surface with a local relaxation time (Bingham, Smagorinsky LES) gives the same bits
on any rank count and process grid (1, 2, 3 ranks, [1, 2, 1] and [2, 2, 1] on 4), across a
periodic axis too, and restarts exactly on another rank count.

The interface cells take the mean tau of their fluid neighbours, ghost cells included, so
the ghosts' tau must be exchanged every step (FreeSurface.h_tau): without it the ghosts
kept the initial tau, 2 ranks differed from 1 and 1 rank was wrong across the periodic y.
The scene is the small dam break (periodic in y, 8 cells thick) for 400 steps.
"""
import csv
import os

import h5py
import numpy as np
import pytest

from mpirun import REPO, run_cli

DAM = os.path.join(REPO, "tests", "scenes", "dambreak_small.toml")
STEPS = 400
COMMON = ["time.end=0.02", "output.every=0.01", "output.series_every=0.0025", "output.checkpoint_every=0.01",
          'output.fields=["fill","flag","velocity","density","pressure","viscosity"]']
MODELS = {
    # plastic viscosity 0.2 Pa s as the newtonian scene's viscosity; a yield stress that plugs
    # the slow parts (tau clipped at tau_max there)
    "bingham": 'rheology = "bingham"\nplastic_viscosity = 0.2\nyield_stress = 2.0\ntau_max = 2.0',
    "les": 'rheology = "newtonian"\nviscosity = 0.02\nles = { model = "smagorinsky", cs = 0.17 }',
}


def scene_file(model, tmp_dir):
    """dambreak_small.toml with the model's [fluid] rheology lines."""
    with open(DAM) as fh:
        text = fh.read()
    old = 'rheology = "newtonian"\nviscosity = 0.2         # tau = 0.53'
    assert old in text
    path = os.path.join(tmp_dir, f"dam_{model}.toml")
    with open(path, "w") as fh:
        fh.write(text.replace(old, MODELS[model]))
    return path


LAYOUTS = {"2": (2, []), "3": (3, []), "grid_1x2x1": (2, ["parallel.grid=[1,2,1]"]),
           "grid_2x2x1": (4, ["parallel.grid=[2,2,1]"])}
SERIES_COLS = ("fluid_mass", "kinetic_energy", "max_velocity", "front_position_x", "tau_clipped_fraction",
               "obstacle.bump.force_x", "obstacle.bump.force_z")


def sets(items):
    return [a for s in items for a in ("--set", s)]


def fields(out, step):
    with h5py.File(os.path.join(out, "snapshots", f"{step:08d}.h5"), "r") as f:
        return {k: f["fields"][k][()] for k in f["fields"]}


def series(out):
    with open(os.path.join(out, "series.csv")) as fh:
        return [{c: r[c] for c in ("step",) + SERIES_COLS} for r in csv.DictReader(fh)]


@pytest.fixture(scope="module", params=list(MODELS))
def runs(tmp_path_factory, request):
    """The model's scene on 1 rank, and a function running it on another layout (cached)."""
    model = request.param
    scene = scene_file(model, str(tmp_path_factory.mktemp(f"scene_{model}")))
    cache = {}

    def get(layout):
        if layout not in cache:
            ranks, extra = (1, []) if layout == "1" else LAYOUTS[layout]
            out = str(tmp_path_factory.mktemp(f"{model}{layout}"))
            run_cli(["run", scene, "--out", out, "--quiet", *sets(COMMON + extra)], ranks=ranks, timeout=600)
            cache[layout] = out
        return cache[layout]

    get.model, get.scene = model, scene
    return get


def assert_same(ref, got, what):
    for step in (STEPS // 2, STEPS):
        a, b = fields(ref, step), fields(got, step)
        assert set(a) == set(b)
        for name in a:
            assert np.array_equal(a[name], b[name]), f"{what}: {name} differs at step {step}"
    assert series(ref) == series(got), f"{what}: series differ"


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_bit_identical_on_any_layout(runs, layout):
    ref = runs("1")
    f = fields(ref, STEPS)
    assert (f["flag"] == 2).sum() > 50  # a free surface
    visc = f["viscosity"][f["flag"] == 1]
    # the relaxation time varies from cell to cell (the eddy viscosity is small at this speed)
    assert visc.max() > {"bingham": 1.5, "les": 1.001}[runs.model] * visc.min()
    assert_same(ref, runs(layout), f"{runs.model} on {layout}")


def test_restart_on_another_rank_count(runs, tmp_path):
    """200 steps on 3 ranks, a restart from its checkpoint on 2: the straight 1-rank run's bits."""
    out = str(tmp_path)
    run_cli(["run", runs.scene, "--out", out, "--quiet", "--steps", str(STEPS // 2), *sets(COMMON)], ranks=3,
            timeout=600)
    run_cli(["run", runs.scene, "--out", out, "--quiet", "--restart", os.path.join(out, "checkpoints"),
             *sets(COMMON)], ranks=2, timeout=600)
    assert_same(runs("1"), out, f"{runs.model} restarted")
