"""The field file: written owner-only and read back; anything wrong in it is one error naming the
file, the key and the value, and a file others can read is refused. The cabinets' NEMA phase
numbering in it (and in a --nema file) is checked against the layout; a run with another
numbering runs the same signals."""
import os

import pytest

import asyncio

from sim_node.config import load_config
from sim_node.episode import EpisodeSpec
from sim_node.field import run_field
from sim_node.network import load_network
from tsc_ros.field import ntcip
from tsc_ros.field.snmp import SnmpCredentials
from tsc_ros.field.targets import AscTarget, FieldFileError, load_nema_file, load_targets, write_targets

NEMA = "\n    nema: {structure: dual_ring, nema_phases: [[2, 6], [3, 7], [1, 5]]}\n"

GOOD = "user: tsc\nauth_key: aaaaaaaaaa\npriv_key: bbbbbbbbbb\nascs:\n  int1: {host: 127.0.0.1, port: 16101}\n"


def _file(tmp_path, text, mode=0o600):
    path = tmp_path / "field.yaml"
    path.write_text(text)
    os.chmod(path, mode)
    return path


@pytest.fixture(scope="module")
def layouts():
    return load_network(load_config("corridor.yaml")).layouts


@pytest.mark.unit
def test_written_owner_only_and_read_back(tmp_path):
    path = write_targets(tmp_path / "f.yaml", SnmpCredentials("u", "k" * 12, "p" * 12),
                         {"int1": AscTarget("127.0.0.1", 16101), "int2": AscTarget("10.0.0.7", 161)})
    assert os.stat(path).st_mode & 0o777 == 0o600
    targets = load_targets(path)
    assert targets.ascs == {"int1": AscTarget("127.0.0.1", 16101), "int2": AscTarget("10.0.0.7", 161)}
    assert targets.credentials == SnmpCredentials("u", "k" * 12, "p" * 12)
    assert load_targets(_file(tmp_path, GOOD.replace(", port: 16101", ""))).ascs["int1"].port == 161


@pytest.mark.parametrize("text, mode, message", [
    (GOOD, 0o644, "mode 0644: readable by others than its owner"),
    (GOOD, 0o640, "mode 0640"),
    (GOOD.replace("16101", "'abc'"), 0o600, "key ascs.int1.port: 'abc': expected an integer 1..65535"),
    (GOOD.replace("16101", "70000"), 0o600, "key ascs.int1.port: 70000"),
    (GOOD.replace("127.0.0.1", "asc-1.local"), 0o600, "key ascs.int1.host: 'asc-1.local': expected an IP address"),
    (GOOD.replace("priv_key: bbbbbbbbbb\n", ""), 0o600, "key priv_key: missing or empty"),
    (GOOD.replace("aaaaaaaaaa", "short"), 0o600, "key auth_key: 5 characters; SNMPv3 keys have 8 or more"),
    (GOOD + "colour: red\n", 0o600, "key colour: unknown"),
    (GOOD + "community: public\n", 0o600, "key community: give either community"),
    ("user: tsc\nauth_key: aaaaaaaaaa\npriv_key: bbbbbbbbbb\nascs: {}\n", 0o600, "key ascs: expected a mapping"),
    ("ascs: [\n", 0o600, "not readable YAML"),
    (GOOD.replace("}\n", ", nema: [[1, 5]]}\n"), 0o600, "key ascs.int1.nema: [[1, 5]]: expected {structure"),
    (GOOD.replace("}\n", ", nema: {structure: ring, nema_phases: [[1]]}}\n"), 0o600,
     "key ascs.int1.nema.structure: 'ring': expected dual_ring or single_ring"),
    (GOOD.replace("}\n", ", nema: {nema_phases: [[1, x]]}}\n"), 0o600,
     "key ascs.int1.nema.nema_phases: [[1, 'x']]: expected a list, per phase, of NEMA phase numbers"),
])
@pytest.mark.unit
def test_bad_files_are_one_error_naming_file_key_and_value(tmp_path, text, mode, message):
    path = _file(tmp_path, text, mode)
    with pytest.raises(FieldFileError) as error:
        load_targets(path)
    assert message in str(error.value) and str(path) in str(error.value) and "\n" not in str(error.value)
    assert "bbbbbbbbbb" not in str(error.value) and "aaaaaaaaaa" not in str(error.value)    # no key in a message


@pytest.mark.unit
def test_a_missing_intersection_and_a_missing_file(tmp_path):
    targets = load_targets(_file(tmp_path, GOOD))
    with pytest.raises(FieldFileError, match="key ascs.int4: missing"):
        targets.target("int4", "field file X")
    with pytest.raises(FieldFileError, match="No such file"):
        load_targets(tmp_path / "none.yaml")


@pytest.mark.unit
def test_a_field_files_nema_mapping_is_read_written_and_checked_against_the_layout(tmp_path, layouts):
    text = "user: tsc\nauth_key: aaaaaaaaaa\npriv_key: bbbbbbbbbb\nascs:\n  int3:\n    host: 10.0.0.3" + NEMA
    targets = load_targets(_file(tmp_path, text))
    mapping = targets.mapping("int3", layouts["int3"], "field file F")
    assert mapping.nema == ((2, 6), (3, 7), (1, 5)) and mapping.structure == ntcip.DUAL_RING
    written = write_targets(tmp_path / "again.yaml", targets.credentials, targets.ascs)
    assert load_targets(written).ascs == targets.ascs
    # without one: derived from the layout
    plain = load_targets(_file(tmp_path, GOOD))
    assert plain.mapping("int1", layouts["int1"], "F") == ntcip.default_mapping(layouts["int1"])
    # a numbering the layout cannot run: the file, the key, the value
    with pytest.raises(ntcip.MappingError) as error:
        targets.mapping("int3", layouts["int2"], "field file F")     # int2 has 2 phases
    assert "field file F: key ascs.int3.nema" in str(error.value) and "3 entries for the 2 phases" in str(error.value)


@pytest.mark.unit
@pytest.mark.parametrize("text, message", [
    ("int9: {nema_phases: [[1, 5]]}\n", "key int9: not a signal of the network"),
    ("int3: {nema_phases: [[1, 2], [3, 7], [4, 8]]}\n", "key int3: nema_phases = [[1, 2], [3, 7], [4, 8]]"),
    ("int2: {structure: single_ring, nema_phases: [[4]]}\n", "1 entries for the 2 phases of int2"),
    ("[1, 2]\n", "expected a mapping of intersection"),
])
def test_a_bad_nema_file_is_one_error_naming_file_key_and_value(tmp_path, layouts, text, message):
    path = tmp_path / "nema.yaml"
    path.write_text(text)
    with pytest.raises((FieldFileError, ntcip.MappingError)) as error:
        load_nema_file(path, layouts)
    assert message in str(error.value) and str(path) in str(error.value) and "\n" not in str(error.value)


@pytest.mark.sim
def test_another_phase_numbering_runs_the_same_signals(tmp_path, layouts):
    """The cabinets of int3 (dual ring, phases numbered 2+6, 3+7, 1+5) and int2 (a single ring,
    4 and 2) against the derived numbering: the mapping is the bridge's and the ASC's alike, so
    the signals, the decisions and the trips are the same, second by second."""
    path = tmp_path / "nema.yaml"
    path.write_text("int3: {structure: dual_ring, nema_phases: [[2, 6], [3, 7], [1, 5]]}\n"
                    "int2: {structure: single_ring, nema_phases: [[4], [2]]}\n")
    nema = load_nema_file(path, layouts)
    runs = {}
    for name, mapping in (("derived", None), ("given", nema)):
        log = tmp_path / f"{name}.log"
        metrics = asyncio.run(run_field(EpisodeSpec("corridor.yaml", "maxpressure", "peak", 1, 120, state_log=str(log)),
                                        transport="direct", log=lambda _: None, nema=mapping))
        runs[name] = (metrics, log.read_text())
    (derived, derived_log), (given, given_log) = runs["derived"], runs["given"]
    assert given_log == derived_log
    assert {k: v for k, v in given.items() if k != "wall_s"} == {k: v for k, v in derived.items() if k != "wall_s"}
    assert derived["decisions"] > 20 and derived["missed_decisions"] == 0
