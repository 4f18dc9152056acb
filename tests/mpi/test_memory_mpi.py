"""Memory per phase on 2 and 3 ranks: the estimate of the largest rank's arrays against the
largest rank's allocated arrays (halo buffers included). See tests/test_memory.py."""
import pytest
from mpi4py import MPI

from test_memory import CASES, compare

pytestmark = [pytest.mark.mpi(min_size=2), pytest.mark.timeout(300)]


@pytest.mark.parametrize("path", list(CASES))
def test_check_memory_per_phase_matches_on_every_rank_count(path):
    compare(path, MPI.COMM_WORLD)
