"""The offline field loop over real SNMP on 127.0.0.1 reproduces the direct run exactly: the
same ASC state machines fed the same commands by the same bridges, in-process without SNMP.
What the ASCs executed keeps the safety invariants; an ASC its bridge cannot reach runs its
own plan and traffic keeps moving."""
import asyncio

import pytest

from sim_node.episode import EpisodeSpec
from sim_node.field import run_field
from sim_node.invariants import check_state_log, read_state_log_header
from sim_node.config import load_config

pytestmark = pytest.mark.sim

LINK_KEYS = ("link", "transport", "wall_s")


@pytest.mark.parametrize("controller, duration_s", [("maxpressure", 200), ("fixed", 120)])
def test_the_snmp_field_run_equals_the_direct_run(tmp_path, controller, duration_s):
    runs = {}
    for transport in ("snmp", "direct"):
        log = tmp_path / f"{transport}.log"
        spec = EpisodeSpec("corridor.yaml", controller, "", 3, duration_s, state_log=str(log))
        runs[transport] = asyncio.run(run_field(spec, transport=transport, log=lambda _: None))
    snmp, direct = ({k: v for k, v in r.items() if k not in LINK_KEYS} for r in (runs["snmp"], runs["direct"]))
    assert snmp == direct
    assert direct["decisions"] > 5 * 5 and direct["completed"] > 0
    assert direct["missed_decisions"] == 0 and direct["backup_entries"] == {f"int{k}": 0 for k in range(1, 6)}
    for ident, figures in runs["snmp"]["link"].items():
        assert figures["failures"] == 0 and figures["requests"] >= 2 * duration_s, (ident, figures)
    assert (tmp_path / "snmp.log").read_text() == (tmp_path / "direct.log").read_text()
    cfg = load_config("corridor.yaml")
    header = read_state_log_header(tmp_path / "snmp.log")
    assert set(header["acyclic"].split(",")) == set(cfg.ids)
    from sim_node.network import load_network
    layouts = load_network(cfg).layouts
    assert check_state_log(tmp_path / "snmp.log", layouts, acyclic=cfg.ids) == []


def test_an_unreachable_asc_is_reported_runs_its_own_plan_and_traffic_keeps_moving(tmp_path):
    lines = []
    log = tmp_path / "states.log"
    spec = EpisodeSpec("corridor.yaml", "maxpressure", "", 1, 100, state_log=str(log))
    metrics = asyncio.run(run_field(spec, transport="snmp", timeout_s=0.2, wrong_port=frozenset({"int3"}),
                                    log=lines.append))
    reported = [line for line in lines if line.startswith("field: int3:")]
    assert reported and "timeout" in reported[0] and "t = 0 s" in reported[0]
    assert metrics["link"]["int3"]["failures"] == metrics["link"]["int3"]["requests"] > 100
    assert all(metrics["link"][i]["failures"] == 0 for i in ("int1", "int2", "int4", "int5"))
    assert metrics["backup_entries"]["int3"] == 0          # never commanded: in its own plan from the start
    assert metrics["completed"] > 0 and metrics["throughput_vph"] > 0
    states = [line.split() for line in log.read_text().splitlines() if " int3 " in line]
    assert len({s[2] for s in states if s[3] == "green"}) >= 2        # int3 changes phases by itself
