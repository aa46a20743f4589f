"""The field path's speed beside the direct path's, side by side in one run: the same controller,
virtual ASCs and bridges, over SNMPv3 on 127.0.0.1 and in-process (no SNMP).

    python bench/field_speed.py [--controller maxpressure] [--duration 120]

Prints per path simulated s per wall s and, for SNMP, each request's round trip (p50/p99) and
the SNMP wall time per decision (every request of the run over the decisions taken).
"""
from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sim_node.episode import EpisodeSpec  # noqa: E402
from sim_node.field import run_field  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="corridor.yaml")
    ap.add_argument("--controller", default="maxpressure")
    ap.add_argument("--duration", type=int, default=120)
    args = ap.parse_args()
    spec = EpisodeSpec(args.config, args.controller, "", 0, args.duration)
    runs = {t: asyncio.run(run_field(spec, transport=t, log=lambda _: None)) for t in ("direct", "snmp")}
    for transport, m in runs.items():
        print(f"{transport:>6}: {m['duration_s'] / m['wall_s']:8.1f} simulated s per wall s "
              f"({m['wall_s']:.1f} wall s for {m['duration_s']} s, {m['decisions']} decisions)")
    snmp = runs["snmp"]
    requests = sum(f["requests"] for f in snmp["link"].values())
    p50 = sorted(f["rtt_p50_ms"] for f in snmp["link"].values())
    p99 = max(f["rtt_p99_ms"] for f in snmp["link"].values())
    print(f"  snmp: {requests} requests, per intersection p50 {p50[0]:.1f}..{p50[-1]:.1f} ms, worst p99 {p99:.1f} ms; "
          f"{1000 * (snmp['wall_s'] - runs['direct']['wall_s']) / max(snmp['decisions'], 1):.0f} ms of SNMP wall time per decision")
    same = {k: v for k, v in snmp.items() if k not in ("link", "transport", "wall_s")} == \
           {k: v for k, v in runs["direct"].items() if k not in ("link", "transport", "wall_s")}
    print(f"  metrics equal: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
