"""decomposition.balance (serial): plane counts, the cost model's fit and the re-split."""
import numpy as np
import pytest

from decomposition import balance as B


def test_plane_counts_place_the_block_at_its_global_planes():
    codes = np.zeros((3, 2, 4), np.int64)
    codes[1] = 1
    codes[2, 0, :] = 2
    out = B.plane_counts(codes, 3, 0, 5, 10)
    assert out.shape == (10, 3)
    assert out[:5].sum() == 0 and out[8:].sum() == 0
    assert out[5].tolist() == [8, 0, 0]
    assert out[6].tolist() == [0, 8, 0]
    assert out[7].tolist() == [4, 0, 4]
    along_z = B.plane_counts(codes, 3, 2, 0, 4)
    assert along_z.sum(axis=1).tolist() == [6, 6, 6, 6]


def test_item_plane_counts():
    x = np.array([[0.05, 0, 0], [0.15, 0, 0], [0.16, 0, 0], [0.99, 0, 0], [1.5, 0, 0]])
    assert B.item_plane_counts(x, 0.0, 0.1, 0, 10).tolist() == [1, 2, 0, 0, 0, 0, 0, 0, 0, 2]


def test_fit_recovers_the_weights_of_synthetic_ranks():
    rng = np.random.default_rng(3)
    true = np.array([2e-9, 15e-9, 60e-9, 3e-9, 0.0])
    m = B.CostModel(["gas", "fluid", "interface", "solid", "particle_cell"], [1e-9, 10e-9, 50e-9, 1e-9, 20e-9],
                    overhead=1e-4)
    for _ in range(6):  # 6 intervals of 4 ranks with varied contents
        counts = rng.integers(0, 20000, size=(4, 5)).astype(float)
        counts[:, 4] = 0  # no particle cells: that weight keeps (about) its fallback
        seconds = 100 * (2e-4 + counts @ true) * (1 + 1e-3 * rng.standard_normal(4))
        m.observe(counts, 100, seconds)
    w = m.fit()
    assert np.allclose(w[:4], true[:4], rtol=0.05)
    assert 1e-4 < m.overhead < 4e-4  # takes what the prior keeps from the weights (it moves no cut)
    assert w[4] == pytest.approx(20e-9, rel=0.1)
    assert m.residual < 0.05  # the prior (one row's weight) costs 3.4% here: fallback 2-3x off
    assert "residual" in m.describe()


def test_fit_keeps_weights_non_negative_and_falls_back_before_data():
    m = B.CostModel(["a", "b"], [1e-9, 1e-9])
    assert m.fit().tolist() == [1e-9, 1e-9] and not m.fitted
    assert "fallback" in m.describe()
    # 'b' cells appear to save time: a negative weight is not allowed
    m.observe([[1000, 0], [1000, 1000]], 1, [2e-6, 1.5e-6])
    m.observe([[2000, 0], [2000, 1000]], 1, [4e-6, 3.6e-6])
    w = m.fit()
    assert np.all(w >= 0)


def test_new_cuts_equalise_the_cost():
    costs = np.zeros(100)
    costs[:20] = 1.0  # all the work in the first fifth
    cuts = B.new_cuts(costs, 2, 1)
    assert cuts[0] == 0 and cuts[-1] == 100
    assert B.imbalance(B.block_costs(costs, cuts)) < 1.01
    cuts4 = B.new_cuts(costs + 0.01, 4, 1)
    # 5 planes of 1.01 per block is the best that whole planes give: [5.05, 5.05, 5.05, 5.85]
    assert B.block_costs(costs + 0.01, cuts4).max() == pytest.approx(5.85)
    assert list(cuts4) == sorted(cuts4) and len(set(cuts4)) == 5


def test_new_cuts_respect_the_minimum_width():
    costs = np.zeros(40)
    costs[0] = 100.0  # one plane holds all the work
    cuts = B.new_cuts(costs, 4, 5)
    widths = np.diff(cuts)
    assert widths.min() >= 5 and cuts[-1] == 40
    with pytest.raises(ValueError):
        B.new_cuts(costs, 4, 11)


def test_new_cuts_uniform_cost_is_the_equal_split():
    assert B.new_cuts(np.ones(12), 3) == (0, 4, 8, 12)
    assert B.new_cuts(np.zeros(12), 3) == (0, 4, 8, 12)
    assert B.new_cuts(np.ones(12), 1) == (0, 12)


def test_new_cuts_minimax_against_brute_force():
    rng = np.random.default_rng(7)
    for _ in range(30):
        n, p, mw = int(rng.integers(6, 14)), int(rng.integers(2, 4)), int(rng.integers(1, 3))
        if n < p * mw:
            continue
        costs = rng.random(n) ** 3
        got = B.block_costs(costs, B.new_cuts(costs, p, mw)).max()
        import itertools

        best = min(B.block_costs(costs, (0,) + c + (n,)).max()
                   for c in itertools.combinations(range(1, n), p - 1)
                   if min(np.diff((0,) + c + (n,))) >= mw)
        assert got <= best * (1 + 1e-6) + 1e-9 * costs.sum()


def test_resplit_pays_over_as_long_as_the_last_cuts_lasted():
    """Balancer.worth: the predicted saving runs over at most HORIZON checks, the steps to the
    end, and the steps the last re-split's cuts lasted; the cost is the last re-split's seconds
    and those of the first steps after it."""
    from types import SimpleNamespace

    from parlbm.balancer import HORIZON, Balancer

    b = Balancer.__new__(Balancer)
    b.run = SimpleNamespace(sim=SimpleNamespace(stop_step=100000), fluid=None)
    b.every, b.history = 100, []
    # 10% drop of max/mean at 2 ms per step: no re-split yet, HORIZON checks
    saved, spent = b.worth(1000, None, 2e-3, 1.1, 0.99)
    assert abs(saved - 2e-3 * 0.1 * HORIZON * 100) < 1e-12 and spent == 0.1
    b.history = [{"step": 700, "seconds": 0.4, "first_step_seconds": 0.05}]
    saved, spent = b.worth(1000, None, 2e-3, 1.1, 0.99)  # the last cuts lasted 300 steps
    assert abs(saved - 2e-3 * 0.1 * 300) < 1e-12 and abs(spent - 0.45) < 1e-12
    b.run.sim.stop_step = 1100  # 100 steps left
    assert abs(b.worth(1000, None, 2e-3, 1.1, 0.99)[0] - 2e-3 * 0.1 * 100) < 1e-12


def test_new_cuts_keep_blocks_within_the_capacity():
    """All the cost in the first planes: without a bound the last block takes the rest; with
    max_width (a z capacity) no block is wider, and the split stays the cheapest within it."""
    c = np.zeros(100)
    c[:10] = 1.0
    free = B.new_cuts(c, 2, 4)
    assert free[1] <= 10 and free[2] - free[1] > 60
    cut = B.new_cuts(c, 2, 4, max_width=60)
    assert max(b - a for a, b in zip(cut, cut[1:])) <= 60 and 40 <= cut[1] <= 60
    three = B.new_cuts(c, 3, 4, max_width=40)
    assert max(b - a for a, b in zip(three, three[1:])) <= 40 and three[-1] == 100
    with pytest.raises(ValueError):
        B.new_cuts(c, 2, 4, max_width=49)  # 100 planes do not fit two blocks of 49



def test_cuts_look_ahead_along_the_trend_of_the_plane_counts():
    """Balancer.ahead: the plane counts extrapolated linearly (at least 0) along their trend
    since the newest check at least the look-ahead ago (else the oldest kept); the first
    check, a zero look-ahead or a check at the same step gives the counts as they are; every
    call keeps its counts for the next."""
    from parlbm.balancer import Balancer

    b = Balancer.__new__(Balancer)
    b._trend = {}
    c0 = np.array([[10.0, 0.0], [4.0, 2.0]])
    assert np.array_equal(b.ahead(2, 100, c0, 500), c0)
    c1 = np.array([[6.0, 1.0], [5.0, 2.0]])  # 100 steps on: -4, +1 and +1, 0 per plane
    got = b.ahead(2, 200, c1, 50)
    assert np.allclose(got, [[4.0, 1.5], [5.5, 2.0]])
    c2 = np.array([[10.0, 1.0], [4.0, 6.0]])  # back, over 200 steps: 0, +1 and 0, +4
    far = b.ahead(2, 300, c2, 1000)  # no check 1000 steps ago: the trend since the oldest (100)
    assert np.allclose(far, [[10.0, 6.0], [4.0, 26.0]])
    near = b.ahead(2, 400, c0, 100)  # from the check at 300: -0, -1 and 0, -4 per 100 steps
    assert np.allclose(near, [[10.0, 0.0], [4.0, 0.0]])  # clipped at 0
    mid = b.ahead(2, 500, c1, 250)  # from the newest check at least 250 steps ago: 200 (c1)
    assert np.allclose(mid, c1)
    assert np.array_equal(b.ahead(2, 600, c1, 0), c1)
    b._trend = {}
    assert np.array_equal(b.ahead(2, 700, c2, 100), c2)  # nothing to extrapolate from


def test_resplits_stay_within_their_budget():
    """Balancer.within_budget: the re-splits so far, their first steps and the next one's
    cost against RESPLIT_BUDGET of the run's predicted wall time (the time so far plus the
    steps left at that pace)."""
    import time as _time
    from types import SimpleNamespace

    from mpi4py import MPI

    from parlbm.balancer import RESPLIT_BUDGET, Balancer

    b = Balancer.__new__(Balancer)
    b.run = SimpleNamespace(comm=MPI.COMM_SELF, sim=SimpleNamespace(stop_step=4000))
    b._clock = (_time.perf_counter() - 10.0, 0)  # 10 s for the first 1000 steps: 40 s predicted
    b.seconds, b.first_step_seconds = 0.5, 0.1
    room = RESPLIT_BUDGET * 40.0 - 0.6
    assert b.within_budget(1000, 0.98 * room)
    assert not b.within_budget(1000, 1.05 * room)
    b.run.sim.stop_step = 1000  # the run ends now: 10 s
    assert not b.within_budget(1000, 0.0)
