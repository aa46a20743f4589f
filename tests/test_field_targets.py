"""The field file: written owner-only and read back; anything wrong in it is one error naming the
file, the key and the value, and a file others can read is refused."""
import os

import pytest

from tsc_ros.field.snmp import SnmpCredentials
from tsc_ros.field.targets import AscTarget, FieldFileError, load_targets, write_targets

pytestmark = pytest.mark.unit

GOOD = "user: tsc\nauth_key: aaaaaaaaaa\npriv_key: bbbbbbbbbb\nascs:\n  int1: {host: 127.0.0.1, port: 16101}\n"


def _file(tmp_path, text, mode=0o600):
    path = tmp_path / "field.yaml"
    path.write_text(text)
    os.chmod(path, mode)
    return path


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
])
def test_bad_files_are_one_error_naming_file_key_and_value(tmp_path, text, mode, message):
    path = _file(tmp_path, text, mode)
    with pytest.raises(FieldFileError) as error:
        load_targets(path)
    assert message in str(error.value) and str(path) in str(error.value) and "\n" not in str(error.value)
    assert "bbbbbbbbbb" not in str(error.value) and "aaaaaaaaaa" not in str(error.value)    # no key in a message


def test_a_missing_intersection_and_a_missing_file(tmp_path):
    targets = load_targets(_file(tmp_path, GOOD))
    with pytest.raises(FieldFileError, match="key ascs.int4: missing"):
        targets.target("int4", "field file X")
    with pytest.raises(FieldFileError, match="No such file"):
        load_targets(tmp_path / "none.yaml")
