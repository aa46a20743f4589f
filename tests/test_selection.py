"""Checkpoint selection against the untrained start: a check replaces the start only when its
paired gain over it on the selection seeds exceeds `--select-margin` standard errors."""
import pytest

from trainer.train import beats_start, paired_against

pytestmark = pytest.mark.unit

START = {"episode": 0, "per_seed_att_s": [75.0, 80.0, 70.0, 78.0, 73.0]}


def check(*deltas):
    return {"episode": 50, "per_seed_att_s": [a + d for a, d in zip(START["per_seed_att_s"], deltas)]}


def test_the_paired_difference_and_its_standard_error():
    mean, se = paired_against(check(-1.0, -3.0, -2.0, -2.0, -2.0), START)
    assert mean == pytest.approx(-2.0) and se == pytest.approx(0.31622776, rel=1e-6)   # std 0.7071 / sqrt 5


@pytest.mark.parametrize("deltas, margin, kept", [
    ((-1.0, -3.0, -2.0, -2.0, -2.0), 2.0, True),          # -2.0 s, se 0.32: well beyond the noise
    ((-4.0, 3.0, -2.0, 1.0, -2.0), 2.0, False),           # -0.8 s, se 1.28: the noise of 5 seeds
    ((-4.0, 3.0, -2.0, 1.0, -2.0), 0.0, True),            # margin 0: any lower mean
    ((0.0, 0.0, 0.0, 0.0, 0.0), 2.0, False),              # the start's own greens: no gain
    ((0.0, 0.0, 0.0, 0.0, 0.0), 0.0, False),              # ... and no lower mean either
    ((-0.5, -0.5, -0.5, -0.5, -0.5), 2.0, True),          # a small gain on every seed
    ((2.0, 1.0, 2.0, 3.0, 2.0), 0.0, False),              # worse than the start
])
def test_a_check_replaces_the_start_only_beyond_the_margin(deltas, margin, kept):
    assert beats_start(check(*deltas), START, margin) is kept


def test_the_start_itself_and_runs_without_a_start_check_are_always_eligible():
    assert beats_start(START, START, 2.0)
    assert beats_start(check(1.0, 1.0, 1.0, 1.0, 1.0), None, 2.0)
    assert beats_start(check(1.0, 1.0, 1.0, 1.0, 1.0), {"episode": 0, "score_att_s": 70.0}, 2.0)   # an old checkpoint's
