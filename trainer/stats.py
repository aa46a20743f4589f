"""The one paired comparison every report of the trainer makes: two controllers (or two
plans, or two checks) run on the same seeds, compared seed by seed."""
from __future__ import annotations

import math
from collections.abc import Sequence


def paired_difference(values: Sequence[float], reference: Sequence[float]) -> tuple[float, float | None]:
    """Mean of values[k] - reference[k] over the seeds k, and its standard error (the per-seed
    differences' sample standard deviation over sqrt(n); None on one seed, where there is no
    spread to estimate). ValueError on lengths that differ or on no seed."""
    if len(values) != len(reference) or not values:
        raise ValueError(f"paired difference: {len(values)} values against {len(reference)} references")
    d = [float(v) - float(r) for v, r in zip(values, reference)]
    mean = sum(d) / len(d)
    if len(d) == 1:
        return mean, None
    return mean, math.sqrt(sum((x - mean) ** 2 for x in d) / (len(d) - 1) / len(d))


def paired_by_seed(a: Sequence[dict], b: Sequence[dict], metric: str) -> tuple[float, float | None, int]:
    """`paired_difference` of `metric` between two lists of per-seed records (each with a
    "seed"), a - b over the seeds both hold: (mean, standard error, seeds)."""
    by_seed = {r["seed"]: float(r[metric]) for r in b}
    common = [r for r in a if r["seed"] in by_seed]
    mean, se = paired_difference([float(r[metric]) for r in common], [by_seed[r["seed"]] for r in common])
    return mean, se, len(common)
