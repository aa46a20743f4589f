"""Turning ratios, their randomization, and the routes built from them."""
from __future__ import annotations

import numpy as np
import pytest

from sim_node.config import load_config
from sim_node.demand import (base_turning_ratios, enumerate_routes, randomize_turning_ratios,
                             scenario_demand)
from sim_node.network import load_network


@pytest.fixture(scope="module")
def corridor():
    cfg = load_config("corridor.yaml")
    return cfg, load_network(cfg)


def per_approach_sums(ratios):
    sums = {}
    for (ident, approach, _), r in ratios.items():
        sums[(ident, approach)] = sums.get((ident, approach), 0.0) + r
    return sums


def test_every_movement_has_a_ratio_and_approaches_sum_to_one(corridor):
    cfg, network = corridor
    ratios = base_turning_ratios(cfg, network)
    movements = {(i, l.approach, l.turn) for i, lay in network.layouts.items() for l in lay.links}
    assert set(ratios) == movements
    assert all(abs(s - 1.0) < 1e-12 for s in per_approach_sums(ratios).values())
    assert ratios[("int3", "W", "L")] == pytest.approx(0.20)


def test_randomized_ratios_sum_to_one_per_approach(corridor):
    ratios = base_turning_ratios(*corridor)
    for seed in range(20):
        drawn = randomize_turning_ratios(ratios, 0.5, np.random.default_rng(seed))
        assert all(abs(s - 1.0) < 1e-12 for s in per_approach_sums(drawn).values())
        assert all(v > 0 for v in drawn.values())


def test_zero_delta_is_the_identity(corridor):
    ratios = base_turning_ratios(*corridor)
    assert randomize_turning_ratios(ratios, 0.0, np.random.default_rng(3)) == pytest.approx(ratios, abs=1e-15)


def test_same_seed_same_ratios_and_new_seed_new_ratios(corridor):
    cfg, network = corridor
    a = scenario_demand(cfg, network, "peak", turning_noise=0.2, seed=7).turning
    b = scenario_demand(cfg, network, "peak", turning_noise=0.2, seed=7).turning
    c = scenario_demand(cfg, network, "peak", turning_noise=0.2, seed=8).turning
    assert a == b and a != c


def test_perturbation_follows_the_paper_formula():
    ratios = {("i", "W", "L"): 0.2, ("i", "W", "R"): 0.1, ("i", "W", "T"): 0.7}
    rng = np.random.default_rng(11)
    eps = np.random.default_rng(11).uniform(-0.3, 0.3, size=3)   # movements in sorted order L, R, T
    drawn = randomize_turning_ratios(ratios, 0.3, rng)
    scaled = np.array([0.2, 0.1, 0.7]) * (1 + eps)
    assert [drawn[("i", "W", t)] for t in "LRT"] == pytest.approx(list(scaled / scaled.sum()), abs=1e-15)


def test_mean_randomized_ratio_stays_close_to_the_original(corridor):
    ratios = base_turning_ratios(*corridor)
    rng = np.random.default_rng(2026)
    draws = [randomize_turning_ratios(ratios, 0.3, rng) for _ in range(4000)]
    for m, r in ratios.items():
        mean = float(np.mean([d[m] for d in draws]))
        assert abs(mean - r) < 0.01 + 0.02 * r, (m, r, mean)
    spread = np.std([d[("int3", "W", "L")] for d in draws])
    assert spread > 0.01     # the noise is really there


def test_route_probabilities_are_exact_products_of_ratios(corridor):
    cfg, network = corridor
    ratios = base_turning_ratios(cfg, network)
    routes = dict(enumerate_routes(network, ratios, network.sources["W"]))
    assert sum(routes.values()) == pytest.approx(1.0)
    straight = next(r for r in routes if r[-1] == "int5_E_end")
    expected = np.prod([ratios[(i, "W", "T")] for i in cfg.ids])
    assert routes[straight] == pytest.approx(expected)
    left_at_1 = next(r for r in routes if r == ("W_end_int1", "int1_int1_N"))
    assert routes[left_at_1] == pytest.approx(ratios[("int1", "W", "L")])


def test_volume_scale_and_hours(corridor):
    cfg, network = corridor
    peak = scenario_demand(cfg, network, "peak")
    off = scenario_demand(cfg, network, "offpeak", volume_scale=0.5)
    assert sum(peak.entry_vph.values()) == pytest.approx(4800)
    assert sum(off.entry_vph.values()) == pytest.approx(900)
