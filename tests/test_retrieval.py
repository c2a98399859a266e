import numpy as np
import pytest

from ksapr.errors import PoseError
from ksapr.posefile import read_poses
from ksapr.runtime.retrieval import PoseRetriever, RetrievalOptions, retrieve_literal


def unit(q):
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def literal_all(p, q, t, qq, dth, qd="euclidean"):
    return np.array([retrieve_literal(p, q, t[i], qq[i], dth, qd) for i in range(len(t))])


@pytest.mark.parametrize("dth", [0.05, 0.3, 1.0, 50.0])
@pytest.mark.parametrize("qd", ["euclidean", "sign_invariant"])
def test_fast_equals_literal_random(dth, qd):
    rng = np.random.default_rng(int(dth * 100))
    p = rng.uniform(-2, 3, (1500, 3))
    q = unit(rng.normal(size=(1500, 4)))
    t = rng.uniform(-3, 4, (300, 3))
    qq = rng.normal(size=(300, 4)) * 3  # unnormalised, as an APR outputs
    r = PoseRetriever(p, q, RetrievalOptions(dth, qd))
    got = r.query_batch(t, qq)
    assert np.array_equal(got, literal_all(p, q, t, qq, dth, qd))
    assert all(r.query(t[i], qq[i]) == got[i] for i in range(0, 300, 7))


def test_points_exactly_on_threshold_and_cell_borders():
    # Database on a lattice with spacing == d_th: many distances are exactly d_th.
    d = 0.25
    g = np.arange(-4, 5) * d
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(1)
    q = unit(rng.normal(size=(len(p), 4)))
    t = p[rng.integers(0, len(p), 200)] + rng.choice([0.0, d, -d], size=(200, 3))
    qq = unit(rng.normal(size=(200, 4)))
    r = PoseRetriever(p, q, d)
    assert np.array_equal(r.query_batch(t, qq), literal_all(p, q, t, qq, d))


def test_tie_break_last_of_equal_minima_wins():
    p = np.zeros((5, 3))
    q = np.tile([1.0, 0, 0, 0], (5, 1))
    q[3] = [0, 1.0, 0, 0]
    r = PoseRetriever(p, q, 1.0)
    assert r.query([0, 0, 0], [1, 0, 0, 0]) == 4  # indices 0,1,2,4 tie: the last wins
    assert retrieve_literal(p, q, [0, 0, 0], [1, 0, 0, 0], 1.0) == 4
    # Duplicates spread over different cells still resolve to the largest index.
    p2 = np.array([[0.0, 0, 0], [0.9, 0, 0], [-0.9, 0, 0], [0.0, 0.9, 0]])
    q2 = np.tile([1.0, 0, 0, 0], (4, 1))
    assert PoseRetriever(p2, q2, 1.0).query([0, 0, 0], [2, 0, 0, 0]) == 3


def test_sign_invariant_deviation():
    p = np.zeros((2, 3))
    q = np.array([[-1.0, 0, 0, 0], [np.cos(0.2), np.sin(0.2), 0, 0]])
    assert PoseRetriever(p, q, RetrievalOptions(1.0)).query([0, 0, 0], [1, 0, 0, 0]) == 1
    assert PoseRetriever(p, q, RetrievalOptions(1.0, "sign_invariant")).query([0, 0, 0], [1, 0, 0, 0]) == 0


def test_null_empty_and_far():
    q1 = np.array([[1.0, 0, 0, 0]])
    assert PoseRetriever(np.zeros((0, 3)), np.zeros((0, 4)), 1.0).query([0, 0, 0], [1, 0, 0, 0]) == -1
    r = PoseRetriever(np.zeros((1, 3)), q1, 0.5)
    assert r.query([0.51, 0, 0], [1, 0, 0, 0]) == -1
    assert r.query([0.5, 0, 0], [1, 0, 0, 0]) == 0  # ≤ d_th
    assert r.query([1e12, -1e12, 3e15], [1, 0, 0, 0]) == -1
    assert r.query_batch(np.zeros((0, 3)), np.zeros((0, 4))).shape == (0,)


def test_degenerate_scale_falls_back_exactly():
    rng = np.random.default_rng(7)
    p = rng.uniform(-1e6, 1e6, (300, 3))
    p[:150] = rng.uniform(0, 1e-3, (150, 3))
    q = unit(rng.normal(size=(300, 4)))
    t = np.concatenate([rng.uniform(0, 1e-3, (50, 3)), p[200:250]])
    qq = unit(rng.normal(size=(100, 4)))
    r = PoseRetriever(p, q, 1e-4)
    assert np.array_equal(r.query_batch(t, qq), literal_all(p, q, t, qq, 1e-4))


def test_bad_input():
    q1 = np.array([[1.0, 0, 0, 0]])
    with pytest.raises(PoseError):
        RetrievalOptions(0.0)
    with pytest.raises(PoseError):
        RetrievalOptions(1.0, "cosine")
    r = PoseRetriever(np.zeros((1, 3)), q1, 1.0)
    with pytest.raises(PoseError):
        r.query([0, 0, 0], [0, 0, 0, 0])
    with pytest.raises(PoseError):
        r.query([np.nan, 0, 0], [1, 0, 0, 0])
    with pytest.raises(PoseError):
        PoseRetriever(np.full((1, 3), np.nan), q1, 1.0)


@pytest.mark.parametrize(
    "apr, ds, scene, dth",
    [
        ("DFNet", "Cambridge", "KingsCollege", 1.5),
        ("MS-Transformer", "Cambridge", "ShopFacade", 1.0),
        ("DFNet", "7Scenes", "heads", 0.2),
        ("MS-Transformer", "7Scenes", "stairs", 0.1),
    ],
)
def test_fast_equals_literal_on_real_predictions(shared_data, apr, ds, scene, dth):
    base = shared_data / "hr-apr" / apr / ds / scene
    train = read_poses(f"{base}_train_gt.txt")
    pred = read_poses(f"{base}_predict.txt")
    n = min(len(pred), 250)
    got = PoseRetriever(train.t, train.q, dth).query_batch(pred.t[:n], pred.q[:n])
    ref = literal_all(train.t, train.q, pred.t[:n], pred.q[:n], dth)
    assert np.array_equal(got, ref)
    assert 0 < (got >= 0).sum() < n  # the filter does something on real data
