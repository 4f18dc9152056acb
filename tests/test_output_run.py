"""Snapshots and snapshots.xdmf of real runs (`parlbm run` on 1-3 ranks): the XDMF of a
2-rank run is valid and loads in VTK's XDMF reader, clump components sit on their clumps,
and output.region / stride / precision / compression give the same bits on any rank count."""
import os

import h5py
import numpy as np
import pytest

from mpirun import REPO, run_cli
from xdmfcheck import vtk_blocks, xdmf_problems

FLUID = os.path.join(REPO, "tests", "scenes", "invariance.toml")
FLUID_SETS = ["--set", "time.end=0.005", "--set", "output.every=0.0025", "--quiet"]  # 50 steps
SIZE, DX = np.array([0.048, 0.024, 0.024]), 0.001
CLUMPS = os.path.join(REPO, "jobs", "scenes", "granular_tetra_barrier.toml")


def snapshots(out):
    d = os.path.join(out, "snapshots")
    return [os.path.join(d, n) for n in sorted(os.listdir(d)) if n.endswith(".h5")]


def read(path, group="fields"):
    with h5py.File(path, "r") as f:
        return {k: f[group][k][()] for k in f[group]}, dict(f.attrs)


def test_xdmf_of_a_2_rank_run(tmp_path):
    """The acceptance check: XML, every named dataset exists with its shape, and VTK loads
    every time step with the fluid on the domain and the values of the snapshot cells."""
    from test_output import vtk_cell_value

    out = str(tmp_path)
    run_cli(["run", FLUID, "--out", out, *FLUID_SETS], ranks=2)
    assert xdmf_problems(out) == []
    paths = snapshots(out)
    assert len(paths) == 3
    rng = np.random.default_rng(0)
    for path in paths:
        fields, attrs = read(path)
        blocks = vtk_blocks(os.path.join(out, "snapshots.xdmf"), attrs["time"])
        grid = blocks["fluid"]
        np.testing.assert_allclose(grid.GetBounds(), [0, SIZE[0], 0, SIZE[1], 0, SIZE[2]], atol=1e-12)
        for p in rng.uniform(0.01, 0.99, (20, 3)) * SIZE:
            i, j, k = (p // DX).astype(int)
            value, _ = vtk_cell_value(grid, "velocity", p)
            np.testing.assert_array_equal(value, fields["velocity"][i, j, k])
            assert vtk_cell_value(grid, "flag", p)[0] == fields["flag"][i, j, k]
    assert np.abs(read(paths[-1])[0]["velocity"]).max() > 0  # the values are not all zero


def test_clump_components_of_a_2_rank_run(tmp_path):
    """Tetrahedral clumps: each snapshot holds 4 component spheres per clump at
    centre + R(q) offset, with their radius and parent id, also as a VTK point set."""
    from parlbm.particles import TETRA_RATIO, ShapeTable, quat_matrix, tetrahedron_components

    out = str(tmp_path)
    # parallel.grid [1, 2, 1]: both ranks hold clumps (they start in x < 0.1 m)
    run_cli(["run", CLUMPS, "--out", out, "--steps", "60", "--quiet", "--set", 'output.fields=["flag"]',
             "--set", "output.every=0.0008", "--set", "parallel.grid=[1,2,1]"], ranks=2, timeout=600)
    assert xdmf_problems(out) == []
    path = snapshots(out)[-1]
    parts, attrs = read(path, "particles")
    comps, _ = read(path, "components")
    n = len(parts["id"])
    assert n == 400 and set(comps) == {"parent", "position", "radius"}
    np.testing.assert_array_equal(comps["parent"], np.repeat(parts["id"], 4))  # sorted by parent
    centre = parts["position"][np.repeat(np.arange(n), 4)]
    rel = (comps["position"] - centre).reshape(n, 4, 3)
    # the centre of mass of four equal spheres on a regular tetrahedron is their mean
    np.testing.assert_allclose(rel.mean(axis=1), 0, atol=1e-12)
    a, b = np.triu_indices(4, 1)
    edges = np.linalg.norm(rel[:, a] - rel[:, b], axis=-1)  # (n, 6): all equal per clump
    np.testing.assert_allclose(edges, np.repeat(edges[:, :1], 6, axis=1), rtol=1e-9)
    np.testing.assert_allclose(comps["radius"].reshape(n, 4), TETRA_RATIO * np.repeat(edges[:, :1], 4, axis=1),
                               rtol=1e-9)
    # the offsets of the unit shape, rotated by the particle's orientation and scaled
    sh = ShapeTable()
    tetra = sh.add(("tetrahedron",), tetrahedron_components())
    first = sh.first[tetra]
    off = sh.off[first:first + 4]
    R = quat_matrix(parts["orientation"])
    expected = np.einsum("nij,kj->nki", R, off) * parts["radius"][:, None, None]
    np.testing.assert_allclose(rel, expected, atol=1e-12)
    assert np.mean(np.abs(R - np.eye(3)).max(axis=(1, 2)) > 0.1) > 0.5  # the clumps are turned
    blocks = vtk_blocks(os.path.join(out, "snapshots.xdmf"), attrs["time"])
    assert set(blocks) == {"fluid", "particles", "components"}
    from vtkmodules.util.numpy_support import vtk_to_numpy

    c = blocks["components"]
    np.testing.assert_array_equal(vtk_to_numpy(c.GetPoints().GetData()), comps["position"])
    np.testing.assert_array_equal(vtk_to_numpy(c.GetPointData().GetArray("parent")), comps["parent"])
    np.testing.assert_array_equal(vtk_to_numpy(c.GetPointData().GetArray("radius")), comps["radius"])
    assert blocks["particles"].GetNumberOfPoints() == n


def test_particles_only_run(tmp_path):
    """fields = [] with particles: no fluid mesh in the snapshots or the XDMF."""
    out = str(tmp_path)
    run_cli(["run", CLUMPS, "--out", out, "--steps", "5", "--quiet"], ranks=1, timeout=600)
    with h5py.File(snapshots(out)[-1], "r") as f:
        assert "fields" not in f
        assert len(f["particles/id"]) == 400 and len(f["components/parent"]) == 1600
    assert not os.path.exists(os.path.join(out, "snapshots", "grid"))
    assert xdmf_problems(out) == []
    assert set(vtk_blocks(os.path.join(out, "snapshots.xdmf"))) == {"particles", "components"}


REGION = ["--set", "output.region={min = [0.010, 0.0, 0.004], max = [0.030, 0.024, 0.020]}",
          "--set", "output.stride=2", "--set", 'output.precision="float32"']


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("full"))
    run_cli(["run", FLUID, "--out", out, *FLUID_SETS], ranks=1)
    return out


@pytest.fixture(scope="module")
def region_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("region1"))
    run_cli(["run", FLUID, "--out", out, *FLUID_SETS, *REGION], ranks=1)
    return out


def test_region_stride_float32_select_the_cells(full_run, region_run):
    full, _ = read(snapshots(full_run)[-1])
    got, attrs = read(snapshots(region_run)[-1])
    sel = (slice(10, 30, 2), slice(0, 24, 2), slice(4, 20, 2))
    assert set(got) == set(full)
    for name, arr in full.items():
        want = arr[sel].astype(np.float32) if arr.dtype.kind == "f" else arr[sel]
        assert got[name].dtype == want.dtype and np.array_equal(got[name], want), name
    assert attrs["stride"] == 2 and list(attrs["first_cell"]) == [10, 0, 4]
    assert attrs["dx"] == pytest.approx(2 * DX) and attrs["lattice_dx"] == DX
    np.testing.assert_allclose(attrs["origin"], [0.0095, -0.0005, 0.0035], atol=1e-15)
    assert xdmf_problems(region_run) == []


@pytest.mark.parametrize("ranks,extra", [(2, []), (3, []), (2, ["--set", 'output.compression="gzip"'])],
                         ids=["2", "3", "2-gzip"])
def test_region_stride_rank_independent(region_run, tmp_path, ranks, extra):
    """The same bits on 2 and 3 ranks (a block that misses the region writes nothing),
    also with gzip compression."""
    out = str(tmp_path)
    run_cli(["run", FLUID, "--out", out, *FLUID_SETS, *REGION, *extra], ranks=ranks)
    assert len(snapshots(out)) == len(snapshots(region_run)) == 3
    for a, b in zip(snapshots(region_run), snapshots(out)):
        ref, ra = read(a)
        got, ga = read(b)
        assert set(ref) == set(got)
        for name in ref:
            assert np.array_equal(ref[name], got[name]), f"{name} differs on {ranks} ranks {extra}"
        for key in ("origin", "dx", "stride", "first_cell", "time", "step"):
            assert np.array_equal(ra[key], ga[key]), key
    if extra:
        with h5py.File(snapshots(out)[-1], "r") as f:
            assert f["fields/velocity"].compression == "gzip"
    assert xdmf_problems(out) == []


def test_inspect_and_plot_on_region_snapshots(region_run, tmp_path):
    from parlbm.plot import field_slice

    text = run_cli(["inspect", region_run]).stdout
    assert "snapshots: 3" in text and "fields density,fill,flag,pressure,velocity" in text
    a, extent, labels, step, t = field_slice(region_run, "velocity", "y=0.0125")
    got, attrs = read(snapshots(region_run)[-1])
    v = got["velocity"][:, 6].astype(float)  # y centre of cell 12 = 0.0125 m: index 6
    assert labels == ["x", "z"] and step == 50
    np.testing.assert_array_equal(a, np.sqrt((v ** 2).sum(axis=-1)))
    assert extent == pytest.approx([0.0095, 0.0295, 0.0035, 0.0195])
    out = tmp_path / "slice.png"
    run_cli(["plot", region_run, "--field", "fill", "--slice", "z=0.01", "--out", str(out)])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_balance_setting_is_not_silently_ignored(tmp_path):
    """parallel.balance on one rank has nothing to balance: the run says so on stderr (and a
    run that does not ask says nothing). On more ranks the balancer runs
    (tests/test_balance_run.py)."""
    scene = os.path.join(REPO, "tests", "scenes", "stable.toml")
    asked = run_cli(["run", scene, "--out", str(tmp_path / "a"), "--steps", "2",
                     "--set", "parallel.balance={every=200, threshold=1.2}"])
    assert "parallel.balance: one rank, nothing to balance" in asked.stderr
    plain = run_cli(["run", scene, "--out", str(tmp_path / "b"), "--steps", "2"])
    assert "balance" not in plain.stderr