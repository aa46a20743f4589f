"""A day on the corridor: the 24-hour profile as a scenario, windows of it, time-of-day plans and
metrics per simulated hour; the bad input that goes with them; a short soak through ROS."""
from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from sim_node import bringup
from sim_node.config import DAY_S, ConfigError, load_config
from sim_node.demand import RATE_STEP_S, scenario_demand, window_rates, write_routes
from sim_node.episode import EpisodeSpec, prepare_episode
from sim_node.fixed_time import fixed_time_plan, time_of_day_plans
from sim_node.invariants import check_state_log, read_state_log
from sim_node.metrics import format_hours, summarize
from sim_node.network import load_network
from trainer import evaluate
from trainer.evaluate import run_episode

REPOSITORY = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPOSITORY / "bench"))


@pytest.fixture(scope="module")
def corridor():
    cfg = load_config("corridor.yaml")
    return cfg, load_network(cfg)


# ---------------------------------------------------------------------------------------------
# demand
# ---------------------------------------------------------------------------------------------

def test_day_demand_keeps_every_hours_volume_and_has_no_step_at_the_boundaries(corridor):
    cfg, network = corridor
    profile = cfg.demand.profile_vph
    rates = window_rates(profile, 0, DAY_S)
    per_hour = rates.reshape(24, 3600 // RATE_STEP_S).mean(axis=1)
    assert per_hour == pytest.approx(profile, abs=1e-9)
    # a step profile would jump by up to 1400 veh/h at 06:00; this one changes a little each minute
    jumps = np.abs(np.diff(np.concatenate([rates, rates[:1]])))     # midnight joins 23:59 to 00:00
    assert jumps.max() < 0.03 * max(profile)
    day = scenario_demand(cfg, network, "day", duration_s=None)
    assert (day.begin_s, day.duration_s, day.clock_s) == (0, DAY_S, 0)
    assert day.due_vehicles() == pytest.approx(sum(profile)) and sum(profile) == 65100
    morning = scenario_demand(cfg, network, "day", begin="06:00", duration_s=6 * 3600)
    assert morning.begin_s == 6 * 3600 and morning.due_vehicles() == pytest.approx(sum(profile[6:12]))
    # a scenario that fixes its hour keeps its constant rate: one flow per entry
    assert scenario_demand(cfg, network, "peak").entry_steps() == [(0, 3600, 1.0)]


def test_day_turning_ratios_are_randomized_as_in_the_other_scenarios(corridor):
    cfg, network = corridor
    a = scenario_demand(cfg, network, "day", turning_noise=0.2, seed=4, duration_s=600)
    peak = scenario_demand(cfg, network, "peak", turning_noise=0.2, seed=4, duration_s=600)
    other = scenario_demand(cfg, network, "day", turning_noise=0.2, seed=5, duration_s=600)
    assert a.turning == peak.turning and a.turning != other.turning


def test_route_file_flows_are_sorted_by_begin_and_follow_the_rate(corridor, tmp_path):
    cfg, network = corridor
    demand = scenario_demand(cfg, network, "day", begin="05:30", duration_s=3600)
    text = write_routes(network, demand, tmp_path / "r.rou.xml").read_text()
    flows = re.findall(r'<flow id="([^"]+)" .*?begin="(\d+)" end="(\d+)" period="exp\(([\d.]+)\)"', text)
    begins = [int(b) for _, b, _, _ in flows]
    assert begins == sorted(begins) and begins[0] == 5 * 3600 + 1800 and len(flows) == 12 * 60
    total = sum(float(rate) * (int(e) - int(b)) for _, b, e, rate in flows)
    assert total == pytest.approx(demand.due_vehicles())
    assert total == pytest.approx((cfg.demand.profile_vph[5] + cfg.demand.profile_vph[6]) / 2, rel=0.05)


# ---------------------------------------------------------------------------------------------
# bad input: one error naming the option and value, exit 2
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("options, named", [
    (["--scenario", "day", "--begin", "25:00"], "--begin '25:00'"),
    (["--scenario", "day", "--begin", "6am"], "--begin '6am'"),
    (["--scenario", "day", "--begin", "06:00", "--duration", "86400"], "--duration 86400"),
    (["--scenario", "day", "--duration", "90000"], "--duration 90000"),
    (["--scenario", "peak", "--begin", "06:00"], "--begin 06:00: scenario 'peak' fixes its hour"),
])
def test_bad_windows_are_refused_by_evaluate_and_bringup(options, named, capsys):
    for cli in (evaluate.main, bringup.main):
        assert cli(["corridor.yaml", "--controller", "fixed", *options]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and named in err[0], err


def test_bad_day_config_names_key_and_value(tmp_path):
    raw = yaml.safe_load((REPOSITORY / "params" / "corridor.yaml").read_text())
    for change, key in ((lambda r: r["demand"]["scenarios"].update(day={"begin": "24:30"}), "demand.scenarios.day.begin"),
                        (lambda r: r["demand"]["scenarios"].update(day={"begin": "12:00", "duration_s": 50000}),
                         "demand.scenarios.day.duration_s"),
                        (lambda r: r["fixed_time"].update(periods={"a": "06:00", "b": "06:00"}), "fixed_time.periods"),
                        (lambda r: r["fixed_time"].update(periods={"a": "6"}), "fixed_time.periods.a")):
        bad = json.loads(json.dumps(raw))
        change(bad)
        path = tmp_path / "bad.yaml"
        path.write_text(yaml.safe_dump(bad))
        with pytest.raises(ConfigError, match=re.escape(key)):
            load_config(path)


# ---------------------------------------------------------------------------------------------
# time-of-day plans
# ---------------------------------------------------------------------------------------------

def test_time_of_day_plans_cover_the_window_with_the_periods_busiest_hour(corridor):
    cfg, network = corridor
    day = time_of_day_plans(network, "day")
    assert [(p.name, p.clock_s // 3600, p.design_vph) for p in day] == [
        ("night", 0, 1200), ("am_peak", 6, 4800), ("midday", 10, 4300), ("pm_peak", 15, 4600),
        ("evening", 19, 3500), ("late_evening", 22, 1300)]
    # the AM peak's plan is the peak hour's: 09:00 is its busiest hour
    assert day[1].plan == fixed_time_plan(network, "peak")
    window = time_of_day_plans(network, "day", "08:30", 3 * 3600)
    assert [(p.name, p.begin_s) for p in window] == [("am_peak", 0), ("midday", 5400)]
    assert len(time_of_day_plans(network, "peak")) == 1


SWITCH_CONFIG = """
fixed_time:
  saturation_flow_vphpl: 900        # critical ratios doubled: the plans' cycles differ a lot
  periods: {quiet: "00:00", busy: "06:00"}
"""


def test_plan_switch_reaches_the_new_plan_and_keeps_every_invariant(tmp_path):
    raw = yaml.safe_load((REPOSITORY / "params" / "corridor.yaml").read_text())
    raw["fixed_time"].update(yaml.safe_load(SWITCH_CONFIG)["fixed_time"])
    path = tmp_path / "switch.yaml"
    path.write_text(yaml.safe_dump(raw))
    spec = EpisodeSpec(str(path), "fixed", "day", 0, 2400, begin="05:40", state_log=str(tmp_path / "states.log"))
    episode = prepare_episode(spec)
    quiet, busy = episode.periods
    assert (quiet.name, busy.name, busy.begin_s) == ("quiet", "busy", 1200)
    assert busy.plan.cycle_s > quiet.plan.cycle_s + 20
    run_episode(spec)
    layouts = episode.network.layouts
    assert check_state_log(Path(spec.state_log), layouts) == []
    segments, _ = read_state_log(Path(spec.state_log))
    for ident, segs in segments.items():
        starts = [s.start_s for s in segs if s.phase_index == 0 and s.interval == "green"]
        old, new = quiet.plan.starts[ident], busy.plan.starts[ident]
        before = [t for t in starts if 300 < t < 1200]
        assert before and all((t - old.offset_s) % quiet.plan.cycle_s == 0 for t in before)
        # the offset is sought within a few cycles, then held; the greens are the new plan's
        after = [t for t in starts if t > 1200 + 3 * busy.plan.cycle_s]
        cycle = sum(new.greens_s) + sum(p.transition_s for p in layouts[ident].phases)
        assert after and all((t - new.offset_s) % cycle == 0 for t in after), (ident, after)
        last = [s for s in segs if s.interval == "green" and s.start_s > after[0] and s.end_s < 2400]
        assert {(s.phase_index, s.end_s - s.start_s) for s in last} == set(enumerate(new.greens_s))


# ---------------------------------------------------------------------------------------------
# metrics per simulated hour
# ---------------------------------------------------------------------------------------------

def test_metrics_per_hour_add_up_to_the_totals(corridor, tmp_path, capsys):
    cfg, _ = corridor
    spec = EpisodeSpec("corridor.yaml", "maxpressure", "day", 1, 2 * 3600 + 600, begin="03:00")
    record = run_episode(spec)
    hours = record["per_hour"]
    assert [(h["clock"], h["duration_s"]) for h in hours] == [("03:00", 3600), ("04:00", 3600), ("05:00", 600)]
    due = sum(h["due"] for h in hours)
    assert due == record["completed"] + record["unfinished"] + record["backlog"]
    assert sum(h["completed"] for h in hours) == record["completed"]
    assert sum(h["att_s"] * h["due"] for h in hours) / due == pytest.approx(record["att_s"])
    for h, vph in zip(hours, (300, 500)):     # Poisson counts within 4 sigma of the profile hour
        assert abs(h["due"] - vph) < 4 * math.sqrt(vph)
    report = summarize("maxpressure", "day", [record, record])
    assert report["per_hour"][1]["att_s"] == hours[1]["att_s"] and report["per_hour"][1]["att_s_std"] == 0
    table = format_hours(report)
    assert "04:00" in table and "05:00 (600 s)" in table
    # the figure of ATT per hour, one line per report
    from sim_node import plot
    paths = []
    for name in ("a", "b"):
        paths.append(tmp_path / f"{name}.json")
        paths[-1].write_text(json.dumps(report))
    assert plot.main([*map(str, paths), "--out", str(tmp_path / "fig")]) == 0
    assert (tmp_path / "fig" / "att_per_hour.png").stat().st_size > 0
    capsys.readouterr()
    # the evaluate CLI prints the same table after the totals
    assert evaluate.main(["corridor.yaml", "--controller", "fixed", "--scenario", "day", "--begin", "02:00",
                          "--duration", "4000", "--seeds", "1"]) == 0
    out = capsys.readouterr().out
    assert "per simulated hour" in out and "02:00" in out and "03:00 (400 s)" in out


# ---------------------------------------------------------------------------------------------
# the soak bench, short: a lockstep window through bringup
# ---------------------------------------------------------------------------------------------

def test_short_soak_through_bringup(tmp_path, ros_domain_id, capsys):
    import soak
    # a generous plan timeout: on a loaded machine a slow answer must not count as missed. The
    # latency check compares wall-clock figures, so this test reads it, not its verdict
    soak.main(["--controller", "fixed", "--begin", "05:50", "--duration", "900", "--period", "300",
               "--modes", "lockstep", "--plan-timeout", "30", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert "[ok] missed decisions 0 of" in out, out
    assert "[ok] RSS growth after period 0" in out and "[ok] state log: 0 invariant violations" in out, out
    assert re.search(r"\[(ok|FAIL)\] decision latency p99 per period", out), out
    report = json.loads((tmp_path / "lockstep.json").read_text())
    periods = report["ros_per_period"]
    assert [(p["clock"], p["end_s"]) for p in periods] == [("05:50", 300), ("05:55", 600), ("06:00", 900)]
    assert sum(p["decisions"] for p in periods) == report["decisions"]
    assert sum(p["decision_latency_count"] for p in periods) == report["decision_latency_count"]
    # lockstep across the 06:00 plan switch is the offline run (the controllers' begin is the sim's)
    offline = run_episode(EpisodeSpec("corridor.yaml", "fixed", "day", 0, 900, begin="05:50"))
    assert report["per_seed"][0]["att_s"] == offline["att_s"]
    assert report["per_hour"][0]["due"] == offline["per_hour"][0]["due"]
