"""The circular replay buffer against a Python FIFO model (hypothesis)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from cemrl_jax import replay
from cemrl_jax.replay import Transition

OBS, ACT = 3, 2


class FifoModel:
    """The buffer as the reference fills it: valid rows appended in row-major order, oldest out."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.slots = [0] * capacity  # row ids; 0 = never written
        self.insert_pos = 0
        self.size = 0

    def add(self, ids: np.ndarray, mask: np.ndarray) -> None:
        for row_id in ids.reshape(-1)[mask.reshape(-1)]:
            self.slots[self.insert_pos] = int(row_id)
            self.insert_pos = (self.insert_pos + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)


def make_batch(ids: np.ndarray) -> Transition:
    """Transitions whose every field encodes its row id (ids >= 1), so a row can be recognised."""
    ids = ids.astype(np.float32)
    return Transition(
        obs=np.stack([ids, -ids, 2 * ids], axis=-1),
        action=np.stack([ids + 0.5, ids - 0.5], axis=-1),
        reward=ids,
        next_obs=np.stack([ids + 1, -ids - 1, 2 * ids + 2], axis=-1),
        done=(ids % 2).astype(np.float32),
    )


def expected_data(model: FifoModel) -> Transition:
    slots = np.asarray(model.slots)
    batch = make_batch(slots)
    unwritten = slots == 0  # an unwritten slot keeps the zeros of init
    return jax.tree.map(lambda x: np.where(unwritten.reshape(-1, *[1] * (x.ndim - 1)), 0, x), batch)


@functools.cache
def jitted(capacity: int):
    """add and sample, compiled once per capacity (and per batch shape)."""
    del capacity  # part of the cache key: the buffer's shapes
    return jax.jit(replay.add), jax.jit(replay.sample, static_argnums=2)


def check_against_model(state: replay.ReplayState, model: FifoModel) -> None:
    assert int(state.insert_pos) == model.insert_pos
    assert int(state.size) == model.size
    for actual, expected in zip(
        jax.tree.leaves(state.data), jax.tree.leaves(expected_data(model)), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(actual), expected)


def check_samples(key, state: replay.ReplayState, model: FifoModel, sample) -> None:
    batch = sample(key, state, 64)
    ids = np.asarray(batch.reward)
    written = {row_id for row_id in model.slots if row_id != 0}
    assert set(ids.astype(int).tolist()) <= written  # never an unwritten (or stale) slot
    # Every field of a sampled transition comes from the same row.
    for actual, expected in zip(
        jax.tree.leaves(batch), jax.tree.leaves(make_batch(ids)), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(actual), expected)


# A few shapes only: each (capacity, shape) pair compiles once. [n] and [pop_size, episode_length];
# 9, 10 and 12 rows exceed capacities 1, 3 and 8 in one add.
lead_shapes = st.sampled_from([(1,), (9,), (2, 5), (3, 4)])


@st.composite
def add_sequences(draw):
    capacity = draw(st.sampled_from([1, 3, 8]))
    adds = []
    for _ in range(draw(st.integers(1, 6))):
        shape = draw(lead_shapes)
        size = int(np.prod(shape))
        mask = draw(st.lists(st.booleans(), min_size=size, max_size=size))
        adds.append(np.asarray(mask).reshape(shape))
    return capacity, adds


@given(add_sequences(), st.integers(0, 2**31 - 1))
def test_property_buffer_is_a_fifo(case, seed):
    capacity, masks = case
    add, sample = jitted(capacity)
    state = replay.init(capacity, OBS, ACT)
    model = FifoModel(capacity)
    next_id = 1
    key = jax.random.key(seed)
    for mask in masks:
        ids = np.arange(next_id, next_id + mask.size).reshape(mask.shape)
        next_id += mask.size
        state = add(state, make_batch(ids), jnp.asarray(mask))
        model.add(ids, mask)
        check_against_model(state, model)
        if model.size > 0:
            key, key_sample = jax.random.split(key)
            check_samples(key_sample, state, model, sample)


@pytest.mark.parametrize("insert_pos", [0, 1, 3])
def test_more_valid_rows_than_capacity_in_one_add(insert_pos):
    capacity = 4
    state = replay.init(capacity, OBS, ACT)
    model = FifoModel(capacity)
    add, _ = jitted(capacity)
    if insert_pos:  # move the insert position first
        ids = np.arange(100, 100 + insert_pos)
        state = add(state, make_batch(ids), jnp.ones(ids.shape, bool))
        model.add(ids, np.ones(ids.shape, bool))
    ids = np.arange(1, 11).reshape(2, 5)  # 10 valid rows, the last 4 (7..10) survive
    mask = np.ones((2, 5), bool)
    state = add(state, make_batch(ids), jnp.asarray(mask))
    model.add(ids, mask)
    check_against_model(state, model)
    assert sorted(np.asarray(state.data.reward).astype(int).tolist()) == [7, 8, 9, 10]
    assert int(state.insert_pos) == (insert_pos + 10) % capacity


def test_masked_rows_are_not_written_and_do_not_count():
    capacity = 8
    state = replay.init(capacity, OBS, ACT)
    ids = np.arange(1, 7).reshape(2, 3)
    mask = np.array([[True, False, True], [False, False, True]])
    state = jitted(capacity)[0](state, make_batch(ids), jnp.asarray(mask))
    assert int(state.size) == 3 and int(state.insert_pos) == 3
    np.testing.assert_array_equal(np.asarray(state.data.reward)[:4], [1, 3, 6, 0])


def test_samples_are_uniform_over_the_filled_part():
    capacity = 10
    state = replay.init(capacity, OBS, ACT)
    ids = np.arange(1, 5)  # 4 of 10 slots filled
    add, sample = jitted(capacity)
    state = add(state, make_batch(ids), jnp.ones(4, bool))
    batch = sample(jax.random.key(0), state, 4000)
    counts = np.bincount(np.asarray(batch.reward).astype(int), minlength=5)
    assert counts[0] == 0  # never the unwritten zeros
    np.testing.assert_allclose(counts[1:] / 4000, 0.25, atol=0.03)


def test_nbytes():
    state = replay.init(5, OBS, ACT)
    assert replay.nbytes(5, OBS, ACT) == sum(x.nbytes for x in jax.tree.leaves(state.data))
