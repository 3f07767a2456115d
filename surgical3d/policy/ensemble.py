"""Executing action chunks: ACT temporal ensembling and the plain action queue, numpy float64.

A chunk predicted at step t holds actions for t … t+k-1, so at step s up to k predictions (made
at max(0, s-k+1) … s) exist for it. :class:`TemporalEnsembler` returns their weighted average
Σ_j w_j a_j / Σ_j w_j with w = exp(-coeff · i). The paper (w_i = exp(-m·i), m = 0.1, "i-th future
action") leaves the index ambiguous, so both readings are here:

* ``"oldest_first"``: i ranks the predictions by age, i = 0 for the oldest (ACT's code and
  LeRobot's ``ACTTemporalEnsembler``); older predictions weigh more for coeff > 0.
* ``"newest_first"``: i is the offset of the action inside the chunk that predicted it (the
  paper's literal reading); the newest prediction (offset 0) weighs most. The weight ratio to
  ``"oldest_first"`` is constant per step, so it equals ``"oldest_first"`` with -coeff.

Unlike ACT's original code, all-zero actions are ordinary predictions (a zero relative action is
legitimate). Only ``anchor="step"`` chunks may be averaged as they are (see
:mod:`surgical3d.demos.actions`). The policy converts its tensors to numpy once per control step.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]

ORDERS = ("oldest_first", "newest_first")


def _check_order(order: str, where: str) -> None:
    if order not in ORDERS:
        raise ValueError(f"{where}: order must be one of {list(ORDERS)}, got {order!r}")


def _check_chunk_size(chunk_size: int, where: str) -> int:
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ValueError(f"{where}: chunk_size must be an integer >= 1, got {chunk_size!r}")
    return int(chunk_size)


def _check_coeff(coeff: float, where: str) -> float:
    if (
        isinstance(coeff, bool)
        or not isinstance(coeff, (int, float, np.floating, np.integer))
        or not np.isfinite(coeff)
    ):
        raise ValueError(f"{where}: coeff must be a finite number, got {coeff!r}")
    return float(coeff)


class TemporalEnsembler:
    """ACT temporal ensembling of one chunk per control step (batch-free, float64).

    ``update(chunk)`` at every step takes the (chunk_size, A) chunk predicted now and returns the
    (A,) action to execute now. Per future step it keeps the weighted sum and the weight sum of
    the predictions made so far; the age rank is clamped at chunk_size - 1 (it cannot exceed it,
    since at most chunk_size chunks cover one step).
    """

    def __init__(self, coeff: float, chunk_size: int, order: str = "oldest_first"):
        _check_order(order, "TemporalEnsembler")
        self.coeff = _check_coeff(coeff, "TemporalEnsembler")
        self.chunk_size = _check_chunk_size(chunk_size, "TemporalEnsembler")
        self.order = order
        #: w_i = exp(-coeff · i), i = 0 … chunk_size - 1.
        self.weights = np.exp(-self.coeff * np.arange(self.chunk_size, dtype=np.float64))
        self.reset()

    def reset(self) -> None:
        """Forget every prediction (call at the start of each episode)."""
        self._num: F64 | None = None  # (chunk_size, A): Σ w·a per future step, row 0 = now
        self._den = np.zeros(self.chunk_size, dtype=np.float64)  # Σ w per future step
        self._count = np.zeros(self.chunk_size, dtype=np.int64)  # predictions per future step

    @property
    def counts(self) -> NDArray[np.int64]:
        """How many predictions cover each of the next chunk_size steps (row 0 = the next step)."""
        return self._count.copy()

    def update(self, chunk: ArrayLike) -> F64:
        """Fold in the chunk (chunk_size, A) predicted at this step; return this step's (A,) action."""
        a = np.asarray(chunk, dtype=np.float64)
        if a.ndim != 2 or a.shape[0] != self.chunk_size:
            raise ValueError(
                f"TemporalEnsembler.update: chunk must have shape ({self.chunk_size}, A), got {tuple(a.shape)}"
            )
        if self._num is None:
            self._num = np.zeros_like(a)
        elif a.shape[1] != self._num.shape[1]:
            raise ValueError(
                f"TemporalEnsembler.update: chunk must have shape ({self.chunk_size}, {self._num.shape[1]}) "
                f"like the earlier chunks of this episode, got {tuple(a.shape)}"
            )
        if self.order == "oldest_first":
            w = self.weights[np.minimum(self._count, self.chunk_size - 1)]
        else:
            w = self.weights  # the offset inside the chunk
        self._num += w[:, None] * a
        self._den += w
        self._count = np.minimum(self._count + 1, self.chunk_size)
        action = self._num[0] / self._den[0]
        # Shift one step: row 0 is done, a new empty row enters at the far end.
        self._num = np.concatenate([self._num[1:], np.zeros_like(self._num[:1])])
        self._den = np.concatenate([self._den[1:], [0.0]])
        self._count = np.concatenate([self._count[1:], [0]])
        return action


def ensemble_closed_form(chunks: ArrayLike, coeff: float, order: str = "oldest_first") -> F64:
    """What :class:`TemporalEnsembler` returns over an episode, computed from the formula at once:
    ``chunks`` (T, k, A), row t predicted at step t -> (T, A) executed actions."""
    _check_order(order, "ensemble_closed_form")
    coeff = _check_coeff(coeff, "ensemble_closed_form")
    c = np.asarray(chunks, dtype=np.float64)
    if c.ndim != 3 or c.shape[1] < 1:
        raise ValueError(f"ensemble_closed_form: chunks must have shape (T, k, A), got {tuple(c.shape)}")
    T, k, _ = c.shape
    steps = np.arange(T)
    oldest = np.maximum(0, steps - k + 1)  # the first step whose chunk covers step s
    num = np.zeros((T, c.shape[2]), dtype=np.float64)
    den = np.zeros(T, dtype=np.float64)
    for offset in range(min(k, T)):
        s = steps[offset:]  # steps covered by the chunk made at s - offset, at that offset
        rank = offset if order == "newest_first" else (s - offset) - oldest[offset:]
        w = np.exp(-coeff * np.asarray(rank, dtype=np.float64)) * np.ones(s.shape)
        num[offset:] += w[:, None] * c[s - offset, offset]
        den[offset:] += w
    return num / den[:, None]


class ActionQueue:
    """No ensembling (LeRobot's deque): execute the first n_action_steps actions of a chunk, one
    per step, and ask for a new chunk only when they are used up."""

    def __init__(self, n_action_steps: int):
        if isinstance(n_action_steps, bool) or not isinstance(n_action_steps, (int, np.integer)) or n_action_steps < 1:
            raise ValueError(f"ActionQueue: n_action_steps must be an integer >= 1, got {n_action_steps!r}")
        self.n_action_steps = int(n_action_steps)
        self._queue: deque[F64] = deque()

    def reset(self) -> None:
        """Drop the queued actions (call at the start of each episode)."""
        self._queue.clear()

    def __len__(self) -> int:
        return len(self._queue)

    @property
    def needs_chunk(self) -> bool:
        """True when the queue is empty and :meth:`push` must be given a new chunk."""
        return not self._queue

    def push(self, chunk: ArrayLike) -> None:
        """Queue the first n_action_steps rows of ``chunk`` (k, A), k >= n_action_steps."""
        a = np.asarray(chunk, dtype=np.float64)
        if a.ndim != 2 or a.shape[0] < self.n_action_steps:
            raise ValueError(
                f"ActionQueue.push: chunk must have shape (k, A) with k >= {self.n_action_steps}, got {tuple(a.shape)}"
            )
        if self._queue:
            raise ValueError(
                f"ActionQueue.push: {len(self._queue)} queued actions are left; push only when needs_chunk"
            )
        self._queue.extend(a[: self.n_action_steps].copy())

    def pop(self) -> F64:
        """The next (A,) action to execute."""
        if not self._queue:
            raise ValueError("ActionQueue.pop: the queue is empty; push a chunk first")
        return self._queue.popleft()
