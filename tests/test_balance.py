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
