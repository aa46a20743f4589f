"""Bad configuration gets one clear error naming the file, the key and the value."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from sim_node.config import PARAMS_DIR, ConfigError, load_config, resolve_config_path

SHIPPED = PARAMS_DIR / "corridor.yaml"


def write(tmp_path: Path, mutate) -> Path:
    raw = yaml.safe_load(SHIPPED.read_text())
    mutate(raw)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def test_shipped_corridor_loads_into_typed_config():
    cfg = load_config("corridor.yaml")
    assert cfg.ids == ("int1", "int2", "int3", "int4", "int5")
    spacing = [b.x_m - a.x_m for a, b in zip(cfg.intersections, cfg.intersections[1:])]
    assert all(140 <= s <= 220 for s in spacing) and len(set(spacing)) > 1
    assert {len(i.phases) for i in cfg.intersections} == {2, 3}
    assert (cfg.signal.yellow_s, cfg.signal.all_red_s) == (3, 2)
    assert cfg.demand.profile_vph[9] == 4800 and cfg.demand.profile_vph[21] == 1800


def test_bare_name_resolves_to_shipped_params(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_config_path("corridor.yaml") == SHIPPED.resolve()
    (tmp_path / "corridor.yaml").write_text(SHIPPED.read_text())
    assert resolve_config_path("corridor.yaml") == (tmp_path / "corridor.yaml").resolve()


def test_presence_zone_defaults_within_the_detector_range_and_stays_out_of_the_config_hash(tmp_path):
    shipped = load_config(SHIPPED)
    assert shipped.detectors.presence_m == 30.0
    unset = load_config(write(tmp_path, lambda r: r.update(detectors={"range_m": 20})))      # no presence_m
    assert unset.detectors.presence_m == 20.0
    # a policy trained without local actuation `presence` does not depend on the zone
    other = load_config(write(tmp_path, lambda r: r["detectors"].update(presence_m=45)))
    assert other.detectors.presence_m == 45.0 and other.config_hash == shipped.config_hash


@pytest.mark.parametrize("mutate, key, value", [
    (lambda r: r["signal"].update(yellow_s=-3), "signal.yellow_s", "-3"),
    (lambda r: r["signal"].update(all_red_s=1.5), "signal.all_red_s", "1.5"),
    (lambda r: r["phase_plans"]["two_phase"][1].update(min_green_s=50, max_green_s=20),
     "phase_plans.two_phase[1].min_green_s", "50"),
    (lambda r: r["demand"]["turning"]["int3"]["W"].update(L=0.5), "demand.turning.int3.W", "0.5"),
    (lambda r: r.update(colour="red"), "colour", "red"),
    (lambda r: r["detectors"].update(rnage_m=30), "detectors.rnage_m", "30"),
    (lambda r: r["detectors"].update(presence_m=150), "detectors.presence_m", "150"),
    (lambda r: r["intersections"][2].update(phase_plan="four_phase"), "intersections[2].phase_plan", "four_phase"),
    (lambda r: r["demand"]["sources"].update(Q=10), "demand.sources.Q", ""),
    (lambda r: r["demand"].update(profile_vph=[1, 2, 3]), "demand.profile_vph", "[1, 2, 3]"),
    (lambda r: r["network"].update(kind="sumo", net_file="missing.net.xml"), "network.net_file", "missing.net.xml"),
    (lambda r: r["intersections"][0].update(neighbours=["int9"]), "int1.neighbours", "int9"),
    (lambda r: r.update(maxpressure={"exit_full_share": 1.5}), "maxpressure.exit_full_share", "1.5"),
    (lambda r: r.update(maxpressure={"jam_spacing_m": 0}), "maxpressure.jam_spacing_m", "0"),
    (lambda r: r.update(maxpressure={"discharge_headway_s": "2s"}), "maxpressure.discharge_headway_s", "2s"),
])
def test_bad_value_names_file_key_and_value(tmp_path, mutate, key, value):
    path = write(tmp_path, mutate)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    message = str(err.value)
    assert str(path) in message and key in message and value in message


def test_malformed_yaml_names_file_and_line(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("name: x\nsignal: {yellow_s: 3\n")
    with pytest.raises(ConfigError, match=r"broken\.yaml: line \d+"):
        load_config(path)


def test_unknown_traffic_light_id_is_refused(tmp_path):
    from sim_node.network import build_generated_net, load_network
    net_file = build_generated_net(load_config("corridor.yaml"))
    raw = yaml.safe_load(SHIPPED.read_text())
    raw["network"] = {"kind": "sumo", "net_file": str(net_file)}
    raw["intersections"].append({"id": "int9"})
    path = tmp_path / "byo.yaml"
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError, match=r"byo\.yaml: intersections\.int9: no traffic light 'int9'"):
        load_network(load_config(path))


def test_evaluate_cli_exits_2_on_bad_config(tmp_path):
    path = write(tmp_path, lambda r: r["signal"].update(yellow_s=0))
    done = subprocess.run([sys.executable, "-m", "trainer.evaluate", str(path), "--seeds", "1"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert "signal.yellow_s = 0" in done.stderr and done.stdout == ""
