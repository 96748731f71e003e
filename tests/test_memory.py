"""SiS's fingerprint memory: the gates, the choice on validation, retrieval that skips its own session."""

import math

import numpy as np
import pytest

from localization.models.memory import (
    OWN_UNSEEN_SHARE,
    UNSEEN_SHARE,
    FingerprintMemory,
    blend,
    choose,
    gate,
    view_weights,
)
from localization.models.sensor_memory import SensorMemory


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
    _, d_any, _ = memory.query(F[groups == 0], 1)
    ret, d_other, _ = memory.query(F[groups == 0], 1, groups[groups == 0])
    assert (d_any < 1e-6).all()  # itself
    np.testing.assert_allclose(ret, y[groups == 0], atol=1e-5)  # the same position, from the other session
    assert memory.d_ref > 0 and (d_other < 1e-3).all()
    with pytest.raises(ValueError, match="rows"):
        FingerprintMemory(F[:1], y[:1])


def test_unseen_view_skips_rows_of_the_query_position():
    rng = np.random.default_rng(2)
    F, y, rows = _world(30, 4, rng)
    memory = FingerprintMemory(F, y)
    ret, d_seen, _ = memory.query(F[::4], 1)
    np.testing.assert_allclose(ret, y[::4], atol=1e-5)  # a twin at its own position
    ret_far, d_far, _ = memory.query(F[::4], 3, away_from=y[::4])
    assert (np.linalg.norm(ret_far - y[::4], axis=1) > 0.1).all() and (d_far > d_seen).all()


def _line_world(rng, n_pos: int = 40, per: int = 2, noise: float = 0.0):
    """Positions 0.5 m apart on a line with smoothly varying fingerprints (neighbouring positions look alike)."""
    x = 0.5 * np.arange(n_pos)
    freq = rng.normal(0, 0.6, 16)

    def code(p):
        return np.c_[np.sin(np.outer(p, freq)), np.cos(np.outer(p, freq))]

    rows = np.repeat(x, per)
    F = code(rows) + noise * rng.normal(size=(len(rows), 32))
    return F, np.c_[rows, np.zeros((len(rows), 2))], code


def test_ratio_is_small_for_a_repeat_visit_and_near_one_between_positions():
    rng = np.random.default_rng(3)
    F, y, code = _line_world(rng, noise=0.03)
    memory = FingerprintMemory(F, y)
    repeat = code(y[::2, 0]) + 0.03 * rng.normal(size=(len(y) // 2, 32))
    between = code(y[::2, 0][:-1] + 0.25)  # halfway to the next position
    ret, _, r_repeat = memory.query(repeat, 1)
    _, _, r_between = memory.query(between, 1)
    np.testing.assert_allclose(ret, y[::2], atol=1e-6)  # the twin is at the query's own position
    assert np.median(r_repeat) < 0.5 and np.median(r_between) > 0.8
    # The unseen view of a repeat visit (rows at its own position skipped) looks like a query between positions.
    _, _, r_unseen = memory.query(repeat, 1, away_from=y[::2])
    assert np.median(r_unseen) > 0.8


def test_ratio_gate_retrieves_repeat_visits_and_falls_back_between_positions():
    """Repeat visits and queries between positions at the same distance from their nearest fingerprint: the
    distance gate alone cannot serve both, the ratio test can, and the choice on validation finds it."""
    rng = np.random.default_rng(4)
    F, y, code = _line_world(rng, n_pos=60)
    memory = FingerprintMemory(F, y)
    x = y[::2, 0][:-1]
    _, d_mid, _ = memory.query(code(x + 0.25), 1)
    # Repeat visits pushed off their own fingerprint by as much as a query between positions is.
    direction = rng.normal(size=(len(x), 32))
    offset = direction / np.linalg.norm(direction, axis=1, keepdims=True) * (d_mid * memory.d_ref)[:, None]
    queries = np.r_[code(x) + offset, code(x + 0.25)]
    truth = np.c_[np.r_[x, x + 0.25], np.zeros((2 * len(x), 2))]
    regressed = truth + rng.normal(0, 0.05, truth.shape)  # better than retrieval between positions (0.25 m)
    retrieved = {k: memory.query(queries, k) for k in (1, 3)}
    _, d, r = retrieved[1]
    assert abs(np.median(d[: len(x)]) / np.median(d[len(x):]) - 1) < 0.05  # the distance cannot tell them apart
    c = choose(regressed, retrieved, truth)
    distance_only = min(v for key, v in c["scores"].items() if key.endswith("rho=inf"))
    assert math.isfinite(c["rho"]) and c["val_mean_error_m"] < 0.7 * distance_only
    ret, d, r = retrieved[c["k"]]
    pred = blend(regressed, ret, d, c["t"], r, c["rho"])
    err = np.linalg.norm(pred - truth, axis=1)
    reg_err = np.linalg.norm(regressed - truth, axis=1)
    assert err[: len(x)].mean() < 0.3 * reg_err[: len(x)].mean()  # repeat visits: retrieved
    assert err[len(x):].mean() < 1.2 * reg_err[len(x):].mean()  # between positions: the regression stays


def test_ratio_gate_only_lowers_the_weight():
    d, r = np.array([0.0, 0.5, 1.0]), np.array([0.1, 0.5, 1.0])
    assert (gate(d, 2.0, r, math.inf) == gate(d, 2.0)).all()
    w = gate(d, 2.0, r, 0.5)
    assert (w <= gate(d, 2.0)).all() and w[0] > 0.99 and w[1] == pytest.approx(0.5 * gate(d, 2.0)[1])
    assert w[2] < 0.01 and (gate(d, 0.0, r, 0.5) == 0).all()


def test_view_weights_plan_for_unseen_positions_only_where_the_data_has_none():
    # a tenth or more of the rows without a twin: the data shows its own unseen positions, and decides alone
    assert view_weights(OWN_UNSEEN_SHARE) == (1.0, 0.0) and view_weights(0.5) == (1.0, 0.0)
    assert view_weights(1.0) == (1.0, 0.0)
    w_rep, w_uns = view_weights(0.0)  # every position repeats: the prior
    assert w_uns == pytest.approx(UNSEEN_SHARE) and w_rep + w_uns == pytest.approx(1.0)
    ramp = [view_weights(p)[1] for p in np.linspace(0.0, OWN_UNSEEN_SHARE, 6)]
    assert all(a > b for a, b in zip(ramp, ramp[1:], strict=False))  # no jump between "none" and "some"
    assert view_weights(OWN_UNSEEN_SHARE / 2)[1] == pytest.approx(UNSEEN_SHARE / 2)
    assert view_weights(0.0, unseen_share=0.0) == (1.0, 0.0)  # a user who only revisits trained positions
    with pytest.raises(ValueError, match="unseen_share"):
        view_weights(0.0, unseen_share=1.5)


def test_weights_decide_between_repeat_visits_and_unseen_positions():
    """The same validation rows, weighted towards repeat visits or towards unseen positions, choose retrieval
    or the regression."""
    rng = np.random.default_rng(6)
    F, y, _ = _world(80, 3, rng)
    memory = FingerprintMemory(F[::3], y[::3])
    q, truth = F[1::3], y[1::3]
    regressed = truth + rng.normal(0, 0.3, truth.shape)
    views = [memory.query(q, k) for k in (1, 3)], [memory.query(q, k, away_from=truth) for k in (1, 3)]
    retrieved = {k: tuple(np.concatenate([views[0][i][j], views[1][i][j]]) for j in range(3))
                 for i, k in enumerate((1, 3))}
    reg2, y2 = np.r_[regressed, regressed], np.r_[truth, truth]
    unseen = np.r_[np.zeros(len(q)), np.ones(len(q))]
    towards_repeat = choose(reg2, retrieved, y2, np.where(unseen == 1, 0.05, 0.95))
    towards_unseen = choose(reg2, retrieved, y2, np.where(unseen == 1, 0.95, 0.05))
    assert towards_repeat["t"] >= 1.0 and towards_unseen["t"] < towards_repeat["t"]
    assert towards_repeat["val_mean_error_m"] < 0.5 * towards_repeat["val_regression_only_m"]
    assert towards_unseen["val_mean_error_m"] <= towards_unseen["val_regression_only_m"]


def test_has_twin_looks_at_labels_of_other_groups_only():
    y = np.array([[0.0, 0, 0], [0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    memory = FingerprintMemory(np.eye(4), y, groups=np.array([0, 1, 0, 1]))
    np.testing.assert_array_equal(memory.has_twin(np.array([[0.1, 0, 0], [1.5, 0, 0]])), [True, False])
    # Position 0 is in both groups, position 1 only in group 0: a group-0 query there has no twin elsewhere.
    np.testing.assert_array_equal(memory.has_twin(y[[0, 2]], groups=np.array([0, 0])), [True, False])


def _concat(parts: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return (parts * mask[:, :, None]).reshape(len(parts), -1)


def test_sensor_memory_compares_a_query_with_rows_taken_with_its_own_sensors():
    rng = np.random.default_rng(0)
    y = rng.uniform(0, 5, (40, 3))
    parts = rng.normal(size=(40, 3, 4)).astype(np.float32)
    mask = np.ones((40, 3), bool)
    mask[:5, 0] = False  # some memory rows lost sensor 1 already
    memory = SensorMemory(parts, mask, y, _concat)
    q = parts[10:20] + 0.01 * rng.normal(size=(10, 3, 4)).astype(np.float32)
    q[:, 2] += 50.0  # sensor 3's part is garbage; the query has lost it
    qmask = np.ones((10, 3), bool)
    qmask[:, 2] = False
    ret, d, _ = memory.query(q, qmask, k=1)
    np.testing.assert_allclose(ret, y[10:20], atol=1e-6)  # every twin found without sensor 3
    full = FingerprintMemory(_concat(parts, mask), y)  # against every-sensor rows the twins are missed
    assert np.abs(full.query(_concat(q, qmask), 1)[0] - y[10:20]).max() > 0.1
    assert np.all(np.isfinite(d))


def test_sensor_memory_with_nothing_to_compare_falls_back_to_the_regression():
    rng = np.random.default_rng(1)
    parts, y = rng.normal(size=(6, 3, 2)).astype(np.float32), rng.uniform(0, 5, (6, 3))
    mask = np.zeros((6, 3), bool)
    mask[:, :2] = True  # no memory row has sensor 3
    memory = SensorMemory(parts, mask, y, _concat, groups=np.zeros(6, int))
    qmask = np.array([[False, False, True], [True, True, False]])
    _, d, _ = memory.query(parts[:2], qmask, k=1)
    assert np.isinf(d[0]) and gate(d, 3.0)[0] == 0.0  # only sensor 3: nothing to compare with
    _, d, _ = memory.query(parts[:2], np.ones((2, 3), bool) & [True, True, False], groups=np.zeros(2, int))
    assert np.isinf(d).all()  # every memory row is in the query's own group
