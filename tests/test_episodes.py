"""Episodes container: splitting at flags, validation errors, select / concatenate, splits."""

import numpy as np
import pytest

from dstacks_jax.data import DatasetError, Episodes, concatenate_episodes, split_by_episode


def _flat(n=30, obs_dim=3, act_dim=2, ends=(4, 11), timeouts=(19,), goals=False, seed=0):
    rng = np.random.default_rng(seed)
    term = np.zeros(n, bool)
    term[list(ends)] = True
    to = np.zeros(n, bool)
    to[list(timeouts)] = True
    return dict(observations=rng.normal(size=(n, obs_dim)), actions=rng.normal(size=(n, act_dim)),
                rewards=rng.normal(size=n), terminals=term, timeouts=to,
                goals=rng.normal(size=(n, 2)) if goals else None)


def test_from_flat_splits_at_terminals_and_timeouts_keeps_trailing_segment():
    ep = Episodes.from_flat(**_flat())
    # ends at 4 (terminal), 11 (terminal), 19 (timeout); 20..29 unfinished but kept.
    np.testing.assert_array_equal(ep.episode_starts, [0, 5, 12, 20])
    np.testing.assert_array_equal(ep.episode_lengths, [5, 7, 8, 10])
    assert ep.num_steps == 30 and ep.num_episodes == 4
    assert (ep.obs_dim, ep.act_dim, ep.goal_dim) == (3, 2, 0)
    assert ep.observations.dtype == np.float32 and ep.terminals.dtype == bool
    assert ep.episode_starts.dtype == np.int64


def test_no_trailing_segment_when_last_step_is_done():
    d = _flat(n=12, ends=(4, 11), timeouts=())
    ep = Episodes.from_flat(**d)
    np.testing.assert_array_equal(ep.episode_lengths, [5, 7])


def test_episode_returns_the_right_slice():
    d = _flat(goals=True)
    ep = Episodes.from_flat(**d)
    e2 = ep.episode(2)
    np.testing.assert_array_equal(e2["observations"], d["observations"][12:20].astype(np.float32))
    np.testing.assert_array_equal(e2["goals"], d["goals"][12:20].astype(np.float32))
    assert e2["timeouts"][-1] and not e2["terminals"].any()
    assert ep.goal_dim == 2
    with pytest.raises(IndexError):
        ep.episode(4)


@pytest.mark.parametrize("field,bad", [("observations", np.nan), ("actions", np.inf),
                                       ("rewards", -np.inf), ("goals", np.nan)])
def test_non_finite_names_source_field_and_index(field, bad):
    d = _flat(goals=True)
    arr = np.array(d[field], dtype=np.float64)
    if arr.ndim == 1:
        arr[17] = bad
    else:
        arr[17, 1] = bad
    d[field] = arr
    with pytest.raises(DatasetError, match=rf"myfile\.hdf5.*'{field}'.*step 17"):
        Episodes.from_flat(**d, source="myfile.hdf5")


def test_mismatched_lengths_wrong_rank_and_empty():
    d = _flat()
    d["actions"] = d["actions"][:-1]
    with pytest.raises(DatasetError, match=r"src.*'actions'.*29 steps"):
        Episodes.from_flat(**d, source="src")
    d = _flat()
    d["observations"] = d["observations"][:, 0]
    with pytest.raises(DatasetError, match=r"'observations'.*rank 2"):
        Episodes.from_flat(**d)
    d = _flat()
    empty = {k: (None if v is None else v[:0]) for k, v in d.items()}
    with pytest.raises(DatasetError, match="no steps"):
        Episodes.from_flat(**empty)


def test_rewards_of_shape_n_by_1_are_accepted():
    d = _flat()
    d["rewards"] = d["rewards"][:, None]
    assert Episodes.from_flat(**d).rewards.shape == (30,)


def test_select_repacks_in_given_order():
    ep = Episodes.from_flat(**_flat(goals=True), metadata={"env": "x"})
    sub = ep.select([3, 0])
    np.testing.assert_array_equal(sub.episode_lengths, [10, 5])
    np.testing.assert_array_equal(sub.episode_starts, [0, 10])
    np.testing.assert_array_equal(sub.observations[:10], ep.observations[20:30])
    np.testing.assert_array_equal(sub.goals[10:], ep.goals[0:5])
    assert sub.metadata == {"env": "x"}


def test_concatenate_keeps_boundaries_even_of_unfinished_episodes():
    a = Episodes.from_flat(**_flat(seed=1))          # last episode unfinished
    b = Episodes.from_flat(**_flat(n=12, ends=(4, 11), timeouts=(), seed=2))
    c = Episodes.concatenate([a, b])
    assert c.num_episodes == 6 and c.num_steps == 42
    np.testing.assert_array_equal(c.episode_starts, [0, 5, 12, 20, 30, 35])
    np.testing.assert_array_equal(c.rewards[30:], b.rewards)
    with pytest.raises(ValueError, match="obs_dim"):
        concatenate_episodes([a, Episodes.from_flat(**_flat(obs_dim=4))])


def test_from_episodes_uses_list_boundaries():
    ep = Episodes.from_flat(**_flat(goals=True))
    parts = [ep.episode(i) for i in range(ep.num_episodes)]
    for p in parts:
        p["terminals"] = np.zeros_like(p["terminals"])
        p["timeouts"] = np.zeros_like(p["timeouts"])
    again = Episodes.from_episodes(parts)
    np.testing.assert_array_equal(again.episode_lengths, ep.episode_lengths)
    np.testing.assert_array_equal(again.goals, ep.goals)


def test_split_by_episode_disjoint_and_covering():
    d = _flat(n=200, ends=tuple(range(9, 200, 10)), timeouts=())
    ep = Episodes.from_flat(**d)
    # Mark each episode by its first reward to identify it after the split.
    tags = {float(ep.episode(i)["rewards"][0]) for i in range(ep.num_episodes)}
    train, val = split_by_episode(ep, 0.25, seed=3)
    assert val.num_episodes == 5 and train.num_episodes == 15
    t_tags = {float(train.episode(i)["rewards"][0]) for i in range(train.num_episodes)}
    v_tags = {float(val.episode(i)["rewards"][0]) for i in range(val.num_episodes)}
    assert not t_tags & v_tags and t_tags | v_tags == tags
    assert train.num_steps + val.num_steps == ep.num_steps
    # Same seed -> same split; another seed -> (almost surely) another split.
    _, val2 = split_by_episode(ep, 0.25, seed=3)
    np.testing.assert_array_equal(val2.rewards, val.rewards)
    _, val3 = split_by_episode(ep, 0.25, seed=4)
    assert not np.array_equal(val3.rewards, val.rewards)


def test_split_edge_cases():
    ep = Episodes.from_flat(**_flat())
    train, val = split_by_episode(ep, 0.0, seed=0)
    assert val is None and train.num_episodes == 4
    one = ep.select([0])
    with pytest.raises(ValueError, match="no training episode"):
        split_by_episode(one, 0.5, seed=0)
    with pytest.raises(ValueError, match="val_fraction"):
        split_by_episode(ep, 1.0, seed=0)
    _, val = split_by_episode(ep, 0.01, seed=0)   # rounds to 0 but > 0 asked: one episode
    assert val.num_episodes == 1
