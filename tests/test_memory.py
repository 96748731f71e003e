"""SiS's fingerprint memory: the gate, the choice on validation, retrieval that skips its own session."""

import math

import numpy as np
import pytest

from localization.models.memory import FingerprintMemory, blend, choose, gate


def test_gate_runs_from_regression_to_retrieval():
    d = np.array([0.0, 1.0, 2.0, 10.0])
    assert (gate(d, 0.0) == 0).all() and (gate(d, math.inf) == 1).all()
    w = gate(d, 1.0)
    assert w[0] == 1.0 and w[1] == pytest.approx(0.5) and w[3] < 1e-3 and (np.diff(w) < 0).all()
    reg, ret = np.zeros((4, 3)), np.ones((4, 3))
    np.testing.assert_allclose(blend(reg, ret, d, 1.0)[:, 0], w, rtol=1e-6)


def _world(n_pos: int, per: int, rng, noise: float = 0.05):
    pos = rng.uniform(0, 5, (n_pos, 3))
    code = rng.normal(size=(n_pos, 8))
    rows = np.repeat(np.arange(n_pos), per)
    return code[rows] + noise * rng.normal(size=(len(rows), 8)), pos[rows], rows


def test_choice_takes_retrieval_where_fingerprints_repeat_and_regression_where_not():
    rng = np.random.default_rng(0)
    F, y, rows = _world(100, 3, rng)
    memory = FingerprintMemory(F[::3], y[::3])
    retrieved = {k: memory.query(F[1::3], k) for k in (1, 3)}
    bad_regression = y[1::3] + rng.normal(0, 1.0, y[1::3].shape)  # the regressor is 1 m off
    c = choose(bad_regression, retrieved, y[1::3])
    assert c["t"] > 0 and c["val_mean_error_m"] < 0.2 * c["val_regression_only_m"]
    # Unseen positions: the nearest fingerprint belongs to another place, the regression is better.
    F2, y2, _ = _world(50, 1, np.random.default_rng(5))
    good_regression = y2 + rng.normal(0, 0.1, y2.shape)
    c2 = choose(good_regression, {k: memory.query(F2, k) for k in (1, 3)}, y2)
    assert c2["t"] < 1.0 and c2["val_mean_error_m"] <= c2["val_regression_only_m"]


def test_validation_queries_never_retrieve_their_own_session():
    rng = np.random.default_rng(1)
    F, y, rows = _world(40, 2, rng, noise=0.0)
    groups = np.tile([0, 1], 40)  # each position once per session
    memory = FingerprintMemory(F, y, groups)
    _, d_any = memory.query(F[groups == 0], 1)
    ret, d_other = memory.query(F[groups == 0], 1, groups[groups == 0])
    assert (d_any < 1e-6).all()  # itself
    np.testing.assert_allclose(ret, y[groups == 0], atol=1e-5)  # the same position, from the other session
    assert memory.d_ref > 0 and (d_other < 1e-3).all()
    with pytest.raises(ValueError, match="rows"):
        FingerprintMemory(F[:1], y[:1])


def test_unseen_view_skips_rows_of_the_query_position():
    rng = np.random.default_rng(2)
    F, y, rows = _world(30, 4, rng)
    memory = FingerprintMemory(F, y)
    ret, d_seen = memory.query(F[::4], 1)
    np.testing.assert_allclose(ret, y[::4], atol=1e-5)  # a twin at its own position
    ret_far, d_far = memory.query(F[::4], 3, away_from=y[::4])
    assert (np.linalg.norm(ret_far - y[::4], axis=1) > 0.1).all() and (d_far > d_seen).all()
