"""Semi-MDP GAE: hand-computed numbers, and agreement with the textbook definitions."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from trainer.mappo import semi_mdp_gae

pytestmark = pytest.mark.unit

GAMMA, LAM = 0.99, 0.95


def test_semi_mdp_gae_matches_hand_computed_unequal_durations():
    # Three decisions of one intersection lasting 5 s, 12 s and 30 s.
    # Transition 1 ends its episode (done); transition 2 starts the next episode and is cut by
    # the time limit, so its tail is bootstrapped from last_value = V(next observation) = 40.
    rewards = [1.0, 2.0, 3.0]
    values = [10.0, 20.0, 30.0]
    durations = [5.0, 12.0, 30.0]
    dones = [0, 1, 0]

    # discounts gamma**tau: 0.99**5 = 0.95099005, 0.99**12 = 0.88638487, 0.99**30 = 0.73970037
    d0, d2 = 0.9509900498999999, 0.7397003733882802
    # k = 2 (truncated): delta2 = 3 + 0.73970037 * 40 - 30 = 3 + 29.58801494 - 30 = 2.58801494
    #                    A2 = delta2 (nothing after the bootstrap)
    a2 = 3.0 + d2 * 40.0 - 30.0
    assert a2 == pytest.approx(2.5880149355312057, abs=1e-12)
    # k = 1 (done): no bootstrap, no carry-over: delta1 = 2 - 20 = -18; A1 = -18
    a1 = -18.0
    # k = 0: delta0 = 1 + 0.95099005 * 20 - 10 = 10.01980100
    #        A0 = delta0 + 0.95099005 * 0.95 * A1 = 10.01980100 - 16.26192985 = -6.24212886
    a0 = (1.0 + d0 * 20.0 - 10.0) + d0 * LAM * a1
    assert a0 == pytest.approx(-6.242128855290002, abs=1e-12)

    advantages, returns = semi_mdp_gae(rewards, values, durations, dones, 40.0, GAMMA, LAM)
    np.testing.assert_allclose(advantages, [-6.242128855290002, -18.0, 2.5880149355312057],
                               rtol=0, atol=1e-12)
    # returns = A + V = [3.75787114, 2.0, 32.58801494]
    np.testing.assert_allclose(returns, [3.7578711447099984, 2.0, 32.588014935531206],
                               rtol=0, atol=1e-12)


def test_last_value_is_ignored_after_a_terminal_transition():
    args = ([1.0, 2.0], [0.5, 0.7], [7.0, 9.0], [0, 1])
    with_zero = semi_mdp_gae(*args, 0.0, GAMMA, LAM)
    with_huge = semi_mdp_gae(*args, 1e6, GAMMA, LAM)
    np.testing.assert_array_equal(with_zero[0], with_huge[0])


def test_truncation_bootstraps_with_the_discount_of_the_last_interval():
    # One truncated transition of 20 s: A = r + gamma**20 * V_next - V.
    adv, ret = semi_mdp_gae([4.0], [3.0], [20.0], [0], 10.0, GAMMA, LAM)
    assert adv[0] == pytest.approx(4.0 + 0.99**20 * 10.0 - 3.0, abs=1e-12)
    assert ret[0] == pytest.approx(4.0 + 0.99**20 * 10.0, abs=1e-12)


def _textbook_gae(rewards, values, dones, last_value, gamma, lam):
    """A_t = sum_l (gamma * lam)^l * delta_{t+l}, summed until the episode ends (one step per
    unit of time, the form of Schulman et al. 2016)."""
    n = len(rewards)
    next_values = np.append(values[1:], last_value)
    deltas = [rewards[t] + gamma * next_values[t] * (1 - dones[t]) - values[t] for t in range(n)]
    advantages = np.zeros(n)
    for t in range(n):
        weight = 1.0
        for j in range(t, n):
            advantages[t] += weight * deltas[j]
            if dones[j]:
                break
            weight *= gamma * lam
    return advantages


transitions = st.integers(1, 12).flatmap(lambda n: st.tuples(
    st.lists(st.floats(-50, 50), min_size=n, max_size=n),
    st.lists(st.floats(-50, 50), min_size=n, max_size=n),
    st.lists(st.sampled_from([0, 1]), min_size=n, max_size=n),
    st.lists(st.floats(1.0, 60.0), min_size=n, max_size=n),
    st.floats(-50, 50)))


@settings(max_examples=60, deadline=None)
@given(transitions)
def test_unit_durations_reduce_to_standard_gae(case):
    rewards, values, dones, _, last_value = case
    ones = np.ones(len(rewards))
    advantages, returns = semi_mdp_gae(rewards, values, ones, dones, last_value, GAMMA, LAM)
    expected = _textbook_gae(rewards, values, dones, last_value, GAMMA, LAM)
    np.testing.assert_allclose(advantages, expected, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(returns, expected + np.asarray(values), rtol=1e-9, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(transitions)
def test_lambda_one_returns_are_time_discounted_reward_sums(case):
    # With lambda = 1 the return of decision k is the reward of every later interval of the
    # same episode discounted by gamma ** (seconds elapsed since decision k), plus the
    # bootstrap value discounted by the time to the end when the episode was truncated.
    rewards, values, dones, durations, last_value = case
    _, returns = semi_mdp_gae(rewards, values, durations, dones, last_value, GAMMA, 1.0)
    n = len(rewards)
    for k in range(n):
        total, elapsed_s = 0.0, 0.0
        for j in range(k, n):
            total += GAMMA**elapsed_s * rewards[j]
            elapsed_s += durations[j]
            if dones[j]:
                break
        else:
            total += GAMMA**elapsed_s * last_value
        assert returns[k] == pytest.approx(total, rel=1e-9, abs=1e-7)


def test_refuses_non_positive_durations_and_ragged_inputs():
    with pytest.raises(ValueError, match="duration"):
        semi_mdp_gae([1.0], [0.0], [0.0], [0], 0.0, GAMMA, LAM)
    with pytest.raises(ValueError, match="shape"):
        semi_mdp_gae([1.0, 2.0], [0.0], [5.0, 5.0], [0, 0], 0.0, GAMMA, LAM)
    with pytest.raises(ValueError, match="dones"):
        semi_mdp_gae([1.0], [0.0], [5.0], [0.5], 0.0, GAMMA, LAM)
