"""trainer.curve_stats reads what a training log says: a return that tracks the delay and moves
by several noise widths (a run that learns), or one that stays while the policy hardens."""
import csv

import numpy as np
import pytest

from trainer.curve_stats import CurveError, curve_stats, main

pytestmark = pytest.mark.unit
HEADER = ["episode", "return", "att_s", "ad_s", "losses/entropy", "losses/explained_variance"]


def write_log(path, returns, ads, entropies, explained=0.5):
    with open(path, "w", newline="") as handle:
        w = csv.writer(handle)
        w.writerow(HEADER)
        for k, (r, a, e) in enumerate(zip(returns, ads, entropies)):
            w.writerow([k, r, a + 40, a, e, explained])


def test_a_run_that_learns_and_one_that_hardens_on_noise(tmp_path, capsys):
    rng = np.random.default_rng(0)
    n = 40
    ad = np.linspace(70, 55, n) + rng.normal(0, 1, n)
    (tmp_path / "learns").mkdir()
    write_log(tmp_path / "learns" / "training.csv", -40 * ad, ad, np.linspace(1.6, 0.8, n))
    s = curve_stats(tmp_path / "learns")
    assert s.episodes == 40 and s.corr_return_ad < -0.95
    assert s.ad_last < s.ad_first - 10 and s.change_in_noise > 3
    assert (s.entropy_first, s.entropy_last) == pytest.approx((1.6, 0.8))
    flat = -2400 + rng.normal(0, 80, n)
    write_log(tmp_path / "flat.csv", flat, 76 + rng.normal(0, 1, n), np.linspace(1.6, 1.0, n))
    f = curve_stats(tmp_path / "flat.csv")
    assert abs(f.change_in_noise) < 1.5 and abs(f.corr_return_ad) < 0.5
    assert main([str(tmp_path / "learns"), str(tmp_path / "flat.csv")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 and "noise widths" in lines[0] and "entropy 1.60 -> 0.80" in lines[0]


def test_a_file_that_is_no_training_log_is_one_error(tmp_path, capsys):
    with pytest.raises(CurveError, match="no such file"):
        curve_stats(tmp_path / "missing.csv")
    (tmp_path / "other.csv").write_text("a,b\n" + "1,2\n" * 10)
    assert main([str(tmp_path / "other.csv")]) == 2
    assert "no numeric column 'return'" in capsys.readouterr().err
    write_log(tmp_path / "short.csv", [1, 2, 3], [1, 2, 3], [1, 1, 1])
    with pytest.raises(CurveError, match="3 episodes"):
        curve_stats(tmp_path / "short.csv")


def test_the_paired_difference_is_the_mean_and_standard_error_of_the_per_seed_differences():
    from trainer.stats import paired_by_seed, paired_difference

    mean, se = paired_difference([10.0, 12.0, 11.0], [9.0, 9.0, 11.0])     # differences 1, 3, 0
    assert mean == pytest.approx(4 / 3)
    assert se == pytest.approx(((1 - 4 / 3) ** 2 + (3 - 4 / 3) ** 2 + (4 / 3) ** 2) ** 0.5 / 2 ** 0.5 / 3 ** 0.5)
    assert paired_difference([5.0], [2.0]) == (3.0, None)
    with pytest.raises(ValueError, match="2 values against 1"):
        paired_difference([1.0, 2.0], [1.0])
    a = [{"seed": 0, "ad_s": 5.0}, {"seed": 1, "ad_s": 7.0}, {"seed": 2, "ad_s": 1.0}]
    b = [{"seed": 1, "ad_s": 6.0}, {"seed": 0, "ad_s": 2.0}]                 # by seed, not by position
    assert paired_by_seed(a, b, "ad_s") == (2.0, 1.0, 2)
