"""The simulator's road network: the intersections' layouts (tsc_ros.layout) with the entry
points and edge successors the demand and the fixed-time plan need, and its JSON description.

`sim_node.network` builds a `Network` from SUMO's net (netconvert, sumolib) and files its
description beside the built net and under the cache index of its config, where
`cached_network` finds it without SUMO.
"""
from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tsc_ros.layout import IntersectionLayout, layout_data, layout_from_data

from .config import ConfigError, NetworkConfig

DESCRIPTION_FORMAT = 2


def cache_root() -> Path:
    """Where built networks and routes are kept: $TSC_ROS_CACHE, else ~/.cache/tsc-ros."""
    env = os.environ.get("TSC_ROS_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "tsc-ros"


@dataclass(frozen=True)
class Network:
    net_file: Path
    layouts: dict[str, IntersectionLayout]
    sources: dict[str, str]            # entry point name -> edge id where vehicles enter
    successors: dict[str, tuple[str, ...]]   # edge -> edges a vehicle may take next (no U-turns)
    config: NetworkConfig
    # the reward's reference speed (tsc_ros.observation.reward): the configured arterial speed of a
    # generated corridor, otherwise the highest speed limit of a controlled incoming lane
    speed_limit_mps: float

    @property
    def config_hash(self) -> str:
        return self.config.config_hash

    @property
    def detector_range_m(self) -> float:
        return self.config.detectors.range_m

    @property
    def presence_m(self) -> float:
        return self.config.detectors.presence_m

    def source_shares(self) -> dict[str, float]:
        """Entry point -> share of the entering volume (`fringe`: equal shares)."""
        shares = self.config.demand.sources
        if set(shares) == {"fringe"}:
            return {name: 1.0 / len(self.sources) for name in self.sources}
        return dict(shares)

    def approach_edges(self) -> dict[str, tuple[str, str]]:
        """Incoming edge -> (intersection id, approach) for every controlled approach."""
        return {l.in_edge: (ident, l.approach) for ident, lay in self.layouts.items() for l in lay.links}


# --------------------------------------------------------------------------------------------
# the network description (JSON)
# --------------------------------------------------------------------------------------------
def network_description(network: Network) -> dict[str, Any]:
    """The network as plain data: everything of it but the config, plus the config's hashes."""
    return {"format": DESCRIPTION_FORMAT,
            "config": {"path": str(network.config.path), "config_hash": network.config.config_hash,
                       "text_hash": network.config.text_hash},
            "net_file": str(network.net_file),
            "speed_limit_mps": network.speed_limit_mps,
            "sources": network.sources,
            "successors": {edge: list(nxt) for edge, nxt in network.successors.items()},
            "layouts": {ident: layout_data(layout) for ident, layout in network.layouts.items()}}


def write_network(network: Network, path: str | Path) -> Path:
    """Write the description atomically (readers never see half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name, dir=path.parent)
    with os.fdopen(fd, "w") as out:
        json.dump(network_description(network), out, indent=1)
        out.write("\n")
    os.replace(tmp, path)
    return path


def description_path(cfg: NetworkConfig) -> Path:
    """Where `sim_node.network.load_network` files the description of `cfg` (by the hashes of
    the config's text and of its structure, which covers a user's net file)."""
    return cache_root() / "layouts" / f"{cfg.text_hash}-{cfg.config_hash}.json"


def cached_network(cfg: NetworkConfig) -> Network:
    """The description of `cfg` that the last network build on this machine wrote."""
    path = description_path(cfg)
    if not path.exists():
        raise ConfigError(f"{cfg.path}: no network description of this config at {path}: build it "
                          f"where SUMO is installed (python -m sim_node.network {cfg.path} --describe FILE) "
                          "and pass the file as parameter network")
    return read_network(path, cfg)


def read_network(path: str | Path, cfg: NetworkConfig) -> Network:
    """The network of `cfg` from the description at `path`; refuses one of another config or a
    malformed one with the file, the key and the value."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such network description") from None
    except (OSError, ValueError) as error:
        raise ConfigError(f"{path}: not a network description: {error}") from None

    def fail(key: str, value: Any, why: str):
        raise ConfigError(f"{path}: {key} = {value!r}: {why}")

    if not isinstance(raw, dict) or raw.get("format") != DESCRIPTION_FORMAT:
        fail("format", raw.get("format") if isinstance(raw, dict) else raw, f"expected {DESCRIPTION_FORMAT}")
    made_for = raw.get("config", {}).get("config_hash") if isinstance(raw.get("config"), dict) else None
    if made_for != cfg.config_hash:
        fail("config.config_hash", made_for, f"the description is of another network than {cfg.path} "
                                              f"(config_hash {cfg.config_hash})")
    try:
        layouts = {ident: layout_from_data(lay) for ident, lay in raw["layouts"].items()}
        network = Network(Path(raw["net_file"]), layouts, dict(raw["sources"]),
                          {edge: tuple(nxt) for edge, nxt in raw["successors"].items()}, cfg,
                          float(raw["speed_limit_mps"]))
    except KeyError as error:
        fail(str(error.args[0]), None, "missing")
    except (TypeError, ValueError, AttributeError) as error:
        fail("layouts", "...", f"malformed: {error}")
    if tuple(network.layouts) != cfg.ids:
        fail("layouts", list(network.layouts), f"expected the intersections of {cfg.path}: {list(cfg.ids)}")
    return network
