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
