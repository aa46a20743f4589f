"""Did a training run learn, and if not, why: what its `training.csv` says.

    python -m trainer.curve_stats RUN [RUN ...]        # a run folder or its training.csv

Per run, from its training episodes (the stochastic policy, on training seeds):
- whether the return tracks the delay: the correlation of episode return and AD (the reward is
  the detectors' view; a weak correlation says it sees little of what the trips suffer);
- whether the return moved: first and last quarter means of return and AD, and the change of
  the return in standard deviations of the first quarter (the episode-to-episode noise);
- whether the policy settled without improving: the entropy of the first and the last episode;
- how much of the return the critic explains in the last quarter.

A run that learns shows a strong negative correlation and a change of a few noise widths; a
return that does not move while the entropy falls is a policy that hardened on noise.
"""
from __future__ import annotations

import argparse
import csv
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class CurveError(ValueError):
    """A file that is no training log (the message names it)."""


@dataclass(frozen=True)
class CurveStats:
    episodes: int
    corr_return_ad: float
    return_first: float
    return_last: float
    ad_first: float
    ad_last: float
    noise: float                 # std of the return over the first quarter
    entropy_first: float
    entropy_last: float
    explained_variance_last: float

    @property
    def change_in_noise(self) -> float:
        """The return's change from the first to the last quarter, in first-quarter stds."""
        return (self.return_last - self.return_first) / self.noise if self.noise > 0 else float("nan")


def _column(rows: list[dict], key: str, path: Path) -> np.ndarray:
    try:
        return np.array([float(r[key]) if r[key] != "" else np.nan for r in rows])
    except (KeyError, ValueError):
        raise CurveError(f"{path}: no numeric column {key!r}: not a trainer.train training.csv") from None


def curve_stats(path: Path) -> CurveStats:
    """The figures of one training log (`path`: a run folder or its training.csv)."""
    path = path / "training.csv" if path.is_dir() else path
    if not path.is_file():
        raise CurveError(f"{path}: no such file")
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    if len(rows) < 8:
        raise CurveError(f"{path}: {len(rows)} episodes; at least 8 are needed for quarters")
    ret, ad = _column(rows, "return", path), _column(rows, "ad_s", path)
    entropy, explained = _column(rows, "losses/entropy", path), _column(rows, "losses/explained_variance", path)
    n, q = len(rows), len(rows) // 4
    return CurveStats(n, float(np.corrcoef(ret, ad)[0, 1]), float(ret[:q].mean()), float(ret[n - q:].mean()),
                      float(ad[:q].mean()), float(ad[n - q:].mean()), float(ret[:q].std()),
                      float(entropy[0]), float(entropy[-1]), float(np.nanmean(explained[n - q:])))


def describe(name: str, s: CurveStats) -> str:
    return (f"{name}: {s.episodes} episodes; corr(return, AD) {s.corr_return_ad:+.2f}; return {s.return_first:.0f} -> "
            f"{s.return_last:.0f} ({s.change_in_noise:+.2f} noise widths), AD {s.ad_first:.1f} -> {s.ad_last:.1f} s "
            f"(first -> last quarter); entropy {s.entropy_first:.2f} -> {s.entropy_last:.2f}; critic explains "
            f"{s.explained_variance_last:.2f} of the return in the last quarter")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m trainer.curve_stats", description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", metavar="RUN", help="a training run's folder or its training.csv")
    args = ap.parse_args(argv)
    try:
        for run in args.runs:
            print(describe(run, curve_stats(Path(run))))
    except CurveError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
