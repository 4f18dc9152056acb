"""Memory per phase: what `parlbm check` predicts (units.memory_estimate, by phase) against the
numpy arrays a built run holds (Run.memory: every buffer reachable from each phase's objects,
parlbm.phases.memory_by_phase), on 1 rank and per rank on 2 and 3 (tests/mpi). Measured errors:
fluid within 5%, free surface within 5%, rheology within 0.1%, granular within 8% (the store's rows
after its first growth), coupling within 9% (its cell lists follow the particles' bounding
boxes)."""
import os

import numpy as np
import pytest
from mpi4py import MPI

from parlbm.phases import memory_by_phase, reachable_buffers
from parlbm.runner import make_run
from parlbm.scene import load_scene
from parlbm.units import LatticeParams, memory_estimate

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TOL = {"fluid": 0.06, "rheology": 0.01, "free surface": 0.06, "granular": 0.10, "coupling": 0.12}
CASES = {  # scene -> the phases it must have
    "tests/scenes/invariance.toml": ["fluid"],
    "tests/scenes/dambreak_small.toml": ["fluid", "free surface"],
    "jobs/scenes/slump.toml": ["fluid", "rheology", "free surface"],
    "jobs/scenes/granular_settling.toml": ["granular"],
    "jobs/scenes/granular_tetra_barrier.toml": ["granular"],
    "jobs/scenes/settling_sphere.toml": ["fluid", "granular", "coupling"],
    "jobs/scenes/suspension_periodic.toml": ["fluid", "granular", "coupling"],
}


def compare(path, comm):
    sc = load_scene(os.path.join(REPO, path))
    run = make_run(sc, comm, None, progress=False)
    run.run(2)  # the particle store grows at its first ghosts
    got = dict(run.memory())
    assert list(got) == CASES[path], "a scene pays only for the phases it needs"
    est = memory_estimate(sc, LatticeParams.from_scene(sc), comm.Get_size()).phases
    assert set(est) == set(got)
    for name, b in got.items():
        largest = comm.allreduce(b, op=MPI.MAX)  # the estimate is the largest rank's
        if comm.Get_rank() == 0 and os.environ.get("PARLBM_SHOW_MEMORY"):
            print(f"memory {comm.Get_size()} {path} {name} {est[name] / largest - 1:+.3f}")
        assert abs(est[name] - largest) <= TOL[name] * largest, (path, name, est[name], largest)


@pytest.mark.parametrize("path", list(CASES))
def test_check_memory_per_phase_matches_the_allocated_arrays(path):
    compare(path, MPI.COMM_WORLD)


def test_memory_walk_counts_every_buffer_once_for_its_owner():
    """A view counts as its base; a buffer two phases reach is the one that holds the array
    (not a view of it); another phase's objects are not entered."""
    class Owner:
        __module__ = "parlbm.fake"

        def __init__(self, **kw):
            self.__dict__.update(kw)

    a, b = np.zeros(1000), np.zeros(10)
    first = Owner(view=a[:10], own=b)
    second = Owner(base=a, nested=Owner(again=a.reshape(10, 100)), other=first)

    class Ph:
        def __init__(self, name, root):
            self.name, self.root = name, root

        def roots(self):
            return (self.root,)

    assert memory_by_phase([Ph("first", first), Ph("second", second)]) == [("first", 80), ("second", 8000)]
    assert sum(n for n, _ in reachable_buffers([second]).values()) == 8080  # enters `first` without a barrier
