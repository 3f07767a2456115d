"""ACT temporal ensembling and the action queue (POLICY.md §1.3, §2.2, acceptance check A3): the
running ensembler against the weighted-average formula written out with plain loops here."""

from __future__ import annotations

import math

import numpy as np
import pytest

from surgical3d.policy.ensemble import ActionQueue, TemporalEnsembler, ensemble_closed_form


def loop_formula(chunks: np.ndarray, m: float, order: str) -> np.ndarray:
    """Σ_j w_j a_j / Σ_j w_j per step s over the predictions made at t = max(0, s-k+1) … s, with
    w_j = exp(-m·j), j = the age rank (0 = oldest) or the offset s - t inside the chunk."""
    T, k, A = chunks.shape
    out = np.zeros((T, A))
    for s in range(T):
        made_at = list(range(max(0, s - k + 1), s + 1))
        num, den = np.zeros(A), 0.0
        for rank, t in enumerate(made_at):
            j = rank if order == "oldest_first" else s - t
            w = math.exp(-m * j)
            num += w * chunks[t, s - t]
            den += w
        out[s] = num / den
    return out


def run(ensembler: TemporalEnsembler, chunks: np.ndarray) -> np.ndarray:
    return np.stack([ensembler.update(c) for c in chunks])


@pytest.fixture(scope="module")
def chunks() -> np.ndarray:
    return np.random.default_rng(17).normal(size=(300, 100, 14))


@pytest.mark.parametrize("order", ["oldest_first", "newest_first"])
@pytest.mark.parametrize("m", [0.01, 0.1])
def test_ensembler_equals_the_formula(chunks, m, order):
    expected = loop_formula(chunks, m, order)
    got = run(TemporalEnsembler(m, 100, order), chunks)
    assert got.shape == (300, 14) and got.dtype == np.float64
    assert np.abs(got - expected).max() <= 1e-6
    assert np.abs(ensemble_closed_form(chunks, m, order) - expected).max() <= 1e-6


def test_the_two_orders_really_differ(chunks):
    oldest = run(TemporalEnsembler(0.1, 100, "oldest_first"), chunks)
    newest = run(TemporalEnsembler(0.1, 100, "newest_first"), chunks)
    assert np.abs(oldest[0] - newest[0]).max() == 0.0  # one prediction: nothing to weigh
    assert np.abs(oldest[50:] - newest[50:]).min() > 0 and np.abs(oldest - newest).max() > 0.1


@pytest.mark.parametrize("m", [0.01, 0.1])
def test_newest_first_is_oldest_first_with_negated_coeff(chunks, m):
    newest = run(TemporalEnsembler(m, 100, "newest_first"), chunks)
    negated = run(TemporalEnsembler(-m, 100, "oldest_first"), chunks)
    assert np.abs(newest - negated).max() <= 1e-9


@pytest.mark.parametrize(
    ("order", "second"), [("oldest_first", (1.0 * 2 + 0.5 * 10) / 1.5), ("newest_first", (0.5 * 2 + 1.0 * 10) / 1.5)]
)
def test_episode_start_counts_only_the_predictions_made_so_far(order, second):
    """k = 3, w = (1, 1/2, 1/4): step 0 has one prediction, step 1 two, step 2 three."""
    ens = TemporalEnsembler(math.log(2), 3, order)
    c0, c1, c2 = np.array([[1.0], [2.0], [3.0]]), np.array([[10.0], [20.0], [30.0]]), np.array([[100.0], [0.0], [0.0]])
    assert ens.update(c0)[0] == 1.0
    assert ens.update(c1)[0] == pytest.approx(second, abs=1e-15)
    third = (1 * 3 + 0.5 * 20 + 0.25 * 100) / 1.75 if order == "oldest_first" else (0.25 * 3 + 0.5 * 20 + 100) / 1.75
    assert ens.update(c2)[0] == pytest.approx(third, abs=1e-13)
    ens.reset()
    np.testing.assert_array_equal(ens.update(c2), [100.0])


def test_all_zero_actions_are_not_dropped():
    """ACT's original mask would skip the all-zero prediction and return (2, 2)."""
    ens = TemporalEnsembler(0.0, 2)
    ens.update(np.array([[1.0, 1.0], [0.0, 0.0]]))
    np.testing.assert_array_equal(ens.update(np.array([[2.0, 2.0], [5.0, 5.0]])), [1.0, 1.0])


def test_counts_clamp_at_chunk_size():
    """After the update at step s, future step u = s+1+p is covered by the chunks made at
    max(0, u-k+1) … s; never more than k, so late steps average exactly k predictions."""
    k, T = 10, 35
    rng = np.random.default_rng(5)
    chunks = rng.normal(size=(T, k, 3))
    ens = TemporalEnsembler(0.1, k)
    for s in range(T):
        ens.update(chunks[s])
        expected = [max(0, s - max(0, s + 1 + p - k + 1) + 1) for p in range(k)]
        np.testing.assert_array_equal(ens.counts, expected)
    assert ens.counts.tolist() == list(range(k - 1, -1, -1))
    # the last step averages exactly the k chunks made at T-k … T-1
    w = np.exp(-0.1 * np.arange(k))
    late = sum(w[j] * chunks[T - k + j, k - 1 - j] for j in range(k)) / w.sum()
    ens2 = TemporalEnsembler(0.1, k)
    np.testing.assert_allclose(run(ens2, chunks)[-1], late, rtol=0, atol=1e-12)


def test_action_queue_pops_the_first_n_actions_then_asks_again():
    q = ActionQueue(3)
    assert q.needs_chunk and len(q) == 0
    first = np.arange(10.0).reshape(5, 2)
    q.push(first)
    popped = []
    while not q.needs_chunk:
        popped.append(q.pop())
    np.testing.assert_array_equal(popped, first[:3])
    second = -first
    q.push(second)
    np.testing.assert_array_equal(q.pop(), second[0])
    assert len(q) == 2
    q.reset()
    assert q.needs_chunk


BAD_INPUTS = [
    (
        lambda: TemporalEnsembler(0.1, 100, "paper"),
        "TemporalEnsembler: order must be one of ['oldest_first', 'newest_first'], got 'paper'",
    ),
    (lambda: TemporalEnsembler(0.1, 0), "TemporalEnsembler: chunk_size must be an integer >= 1, got 0"),
    (lambda: TemporalEnsembler(float("nan"), 10), "TemporalEnsembler: coeff must be a finite number, got nan"),
    (
        lambda: TemporalEnsembler(0.1, 4).update(np.zeros((3, 2))),
        "TemporalEnsembler.update: chunk must have shape (4, A), got (3, 2)",
    ),
    (
        lambda: TemporalEnsembler(0.1, 4).update(np.zeros(4)),
        "TemporalEnsembler.update: chunk must have shape (4, A), got (4,)",
    ),
    (
        lambda: ensemble_closed_form(np.zeros((5, 4, 2)), 0.1, "newest"),
        "ensemble_closed_form: order must be one of ['oldest_first', 'newest_first'], got 'newest'",
    ),
    (
        lambda: ensemble_closed_form(np.zeros((5, 4)), 0.1),
        "ensemble_closed_form: chunks must have shape (T, k, A), got (5, 4)",
    ),
    (lambda: ActionQueue(0), "ActionQueue: n_action_steps must be an integer >= 1, got 0"),
    (
        lambda: ActionQueue(3).push(np.zeros((2, 7))),
        "ActionQueue.push: chunk must have shape (k, A) with k >= 3, got (2, 7)",
    ),
    (lambda: ActionQueue(3).pop(), "ActionQueue.pop: the queue is empty; push a chunk first"),
]


@pytest.mark.parametrize(
    ("call", "message"), BAD_INPUTS, ids=[m.split(":")[0] + str(i) for i, (_, m) in enumerate(BAD_INPUTS)]
)
def test_bad_inputs(call, message):
    with pytest.raises(ValueError) as err:
        call()
    assert str(err.value) == message


def test_action_width_must_stay_the_same_within_an_episode():
    ens = TemporalEnsembler(0.1, 4)
    ens.update(np.zeros((4, 14)))
    with pytest.raises(ValueError) as err:
        ens.update(np.zeros((4, 7)))
    assert str(err.value) == (
        "TemporalEnsembler.update: chunk must have shape (4, 14) like the earlier chunks of this episode, got (4, 7)"
    )
    ens.reset()
    assert ens.update(np.ones((4, 7))).shape == (7,)


def test_push_while_actions_are_queued_is_refused():
    q = ActionQueue(3)
    q.push(np.zeros((5, 2)))
    q.pop()
    with pytest.raises(ValueError) as err:
        q.push(np.zeros((5, 2)))
    assert str(err.value) == "ActionQueue.push: 2 queued actions are left; push only when needs_chunk"
