"""A Fast DDS profile for a run spread over several hosts: the sim node on one, the controllers
on others (a field deployment: one controller computer per cabinet).

    python -m tsc_ros.dds_profile --address 10.0.0.2 --peers 10.0.0.1,10.0.0.3 > fastdds_hosts.xml
    TSC_ROS_DDS_PROFILE=fastdds_hosts.xml python -m tsc_ros.controller --bundle ... --intersection int3

Each host gets its own file: UDPv4 on its own `--address` only (every socket bound there, no
shared memory, no multicast), discovery by unicast to every host of the run (`--peers` and
itself). `tsc_ros.ros_environment` uses the file named by `TSC_ROS_DDS_PROFILE` instead of the
loopback profile. docs/ros.md, "Across hosts", says what the firewall must let through.
"""
from __future__ import annotations

import argparse
import ipaddress
import sys
from collections.abc import Sequence
from xml.sax.saxutils import escape

# discovery reaches the participant ids 0..N-1 of each peer: one participant per ROS process
MAX_INITIAL_PEERS_RANGE = 32


class DdsProfileError(ValueError):
    """An address that cannot go into a profile (the message names the option and the value)."""


def _address(text: str, option: str) -> str:
    try:
        address = ipaddress.IPv4Address(text.strip())
    except ValueError:
        raise DdsProfileError(f"{option} {text!r}: expected an IPv4 address") from None
    if address.is_multicast or address.is_unspecified:
        raise DdsProfileError(f"{option} {text!r}: a host's own unicast address, not {address}")
    return str(address)


def hosts_profile(address: str, peers: Sequence[str]) -> str:
    """The profile of the host at `address` in a run whose other hosts are `peers`."""
    own = _address(address, "--address")
    others = [_address(p, "--peers") for p in peers]
    if own in others:
        raise DdsProfileError(f"--peers: {own} is this host's own --address")

    def locator(ip: str) -> str:
        return f"            <locator><udpv4><address>{escape(ip)}</address></udpv4></locator>"
    peer_locators = "\n".join(locator(ip) for ip in [own, *others])
    return f"""<?xml version="1.0" encoding="UTF-8" ?>
<!--
  tsc-ros across hosts: this host is {own}, the run's others {', '.join(others) or 'none'}
  (python -m tsc_ros.dds_profile). UDPv4 bound to {own} only, no shared memory, no multicast;
  discovery by unicast to the participant ids 0..{MAX_INITIAL_PEERS_RANGE - 1} of every host.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>tsc_udp_host</transport_id>
        <type>UDPv4</type>
        <maxInitialPeersRange>{MAX_INITIAL_PEERS_RANGE}</maxInitialPeersRange>
        <interfaceWhiteList>
          <address>{escape(own)}</address>
        </interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="tsc_ros_hosts" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>tsc_udp_host</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <builtin>
          <metatrafficUnicastLocatorList>
{locator(own)}
          </metatrafficUnicastLocatorList>
          <initialPeersList>
{peer_locators}
          </initialPeersList>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tsc_ros.dds_profile", description=__doc__.split("\n\n")[0])
    ap.add_argument("--address", required=True, help="this host's own IPv4 address on the run's network")
    ap.add_argument("--peers", required=True, help="the run's other hosts, comma-separated IPv4 addresses")
    args = ap.parse_args(argv)
    try:
        sys.stdout.write(hosts_profile(args.address, [p for p in args.peers.split(",") if p.strip()]))
    except DdsProfileError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
