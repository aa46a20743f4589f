"""Green plan authentication without ROS processes (msgs_py.plan_auth and the codec's `auth` key).

Key files: written 0600 whatever the umask, refused with group/other permissions (naming file and
mode), with content other than one line of 64 hex digits, or missing. The canonical bytes change
with every field and are unambiguous; a plan signed, serialized and decoded (our CDR writer and
rclpy's) verifies; a change to any field, another key, a malformed tag, no tag (a stock plan)
and a second plan for an authenticated decision do not. Rotation: a replaced key file is picked
up by signer and verifier; the previous key is accepted for the rotation window only; a
replacement that cannot be read is refused and the key in use stays.
"""
from __future__ import annotations

import dataclasses
import math
import os
import stat

import pytest
from rclpy.serialization import serialize_message

from msgs_py.messages import GreenPlan
from msgs_py.plan_auth import (BAD_SIGNATURE, MALFORMED_TAG, REPLAYED, UNKNOWN_KEY, UNSIGNED, KeyFile, PlanKeyError,
                               PlanVerifier, canonical_plan_bytes, read_plan_key, sign_plan, write_plan_key)
from msgs_py.ros_codec import deserialize_green_plan, encode_green_plan, serialize_green_plan

PLAN = GreenPlan(intersection="int3", stamp_s=42.0, decision_id=7, phase_index=1, green_s=23.5, delta_s=1.5,
                 controller="rl:corridor_mappo")


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def keys(tmp_path):
    key = write_plan_key(tmp_path / "int3.key")
    clock = Clock()
    return key, PlanVerifier({"int3": tmp_path / "int3.key"}, rotation_window_s=30.0, clock=clock), clock


def through_the_wire(plan: GreenPlan) -> GreenPlan:
    return deserialize_green_plan(serialize_green_plan(plan))


def test_a_key_file_is_written_owner_only_whatever_the_umask(tmp_path):
    old = os.umask(0)
    try:
        key = write_plan_key(tmp_path / "k.key")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "k.key").stat().st_mode) == 0o600
    assert read_plan_key(tmp_path / "k.key") == key
    assert write_plan_key(tmp_path / "k.key").key_id != key.key_id       # a fresh key, replaced in place


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o644, 0o660])
def test_a_key_file_others_may_read_is_refused_naming_file_and_mode(tmp_path, mode):
    path = tmp_path / "int3.key"
    write_plan_key(path)
    os.chmod(path, mode)
    with pytest.raises(PlanKeyError) as error:
        read_plan_key(path)
    assert str(path) in str(error.value) and f"mode {mode:04o}" in str(error.value)


@pytest.mark.parametrize("content,says", [
    ("", "0 key lines"),
    ("ab" * 32 + "\n" + "cd" * 32 + "\n", "2 key lines"),
    ("ab" * 31 + "\n", "not 64 hex digits"),
    ("zz" * 32 + "\n", "not 64 hex digits"),
])
def test_a_key_file_without_one_key_line_is_refused(tmp_path, content, says):
    path = tmp_path / "int3.key"
    path.write_text(content)
    os.chmod(path, 0o600)
    with pytest.raises(PlanKeyError, match=says) as error:
        read_plan_key(path)
    assert str(path) in str(error.value)


def test_a_missing_key_file_is_named(tmp_path):
    with pytest.raises(PlanKeyError, match=f"{tmp_path / 'nope.key'}: no such file"):
        read_plan_key(tmp_path / "nope.key")


def test_the_canonical_bytes_change_with_every_field_and_are_unambiguous():
    base = canonical_plan_bytes(PLAN)
    changes = dict(intersection="int2", stamp_s=43.0, decision_id=8, phase_index=0, green_s=23.500000000000004,
                   delta_s=-1.5, controller="rogue")
    for name, value in changes.items():
        assert canonical_plan_bytes(dataclasses.replace(PLAN, **{name: value})) != base, name
    assert canonical_plan_bytes(dataclasses.replace(PLAN, auth="anything")) == base      # the tag is not covered
    # length prefixes: moving text from one field to the next changes the bytes
    a = dataclasses.replace(PLAN, intersection="int31", controller="x")
    b = dataclasses.replace(PLAN, intersection="int3", controller="1x")
    assert canonical_plan_bytes(a) != canonical_plan_bytes(b)


def test_a_signed_plan_survives_both_encoders_and_verifies(keys):
    key, verifier, _ = keys
    signed = sign_plan(PLAN, key)
    assert through_the_wire(signed) == signed
    from msgs_py.ros_codec import deserialize_green_plan as from_bytes
    assert from_bytes(serialize_message(encode_green_plan(signed))) == signed     # rclpy's bytes
    assert verifier.verify("int3", through_the_wire(signed)) == (None, [])


@pytest.mark.parametrize("name,value", [("green_s", 55.0), ("phase_index", 0), ("decision_id", 8),
                                        ("stamp_s", 41.0), ("delta_s", 0.0), ("controller", "rogue"),
                                        ("intersection", "int2")])
def test_a_changed_field_breaks_the_signature(keys, name, value):
    key, verifier, _ = keys
    forged = dataclasses.replace(sign_plan(PLAN, key), **{name: value})
    assert verifier.verify("int3", through_the_wire(forged))[0] == BAD_SIGNATURE


def test_unsigned_wrong_key_and_malformed_tags_fail(keys, tmp_path):
    key, verifier, _ = keys
    stock = deserialize_green_plan(serialize_message(encode_green_plan(PLAN)))       # ros2 topic pub's
    assert stock.auth == "" and verifier.verify("int3", stock)[0] == UNSIGNED
    other = write_plan_key(tmp_path / "other.key")
    assert verifier.verify("int3", sign_plan(PLAN, other))[0] == UNKNOWN_KEY
    good = sign_plan(PLAN, key).auth
    for tag in ("hmac-md5:" + good.split(":", 1)[1], good[:-2], good.upper(), "hmac-sha256", good[:-1] + "é"):
        assert verifier.verify("int3", dataclasses.replace(PLAN, auth=tag))[0] == MALFORMED_TAG, tag
    # another intersection's key on this one's topic
    int2 = write_plan_key(tmp_path / "int2.key")
    both = PlanVerifier({"int3": tmp_path / "int3.key", "int2": tmp_path / "int2.key"})
    assert both.verify("int3", sign_plan(PLAN, int2))[0] == UNKNOWN_KEY


def test_a_decision_is_authenticated_once(keys):
    key, verifier, _ = keys
    assert verifier.verify("int3", sign_plan(PLAN, key))[0] is None
    assert verifier.verify("int3", sign_plan(PLAN, key))[0] == REPLAYED                     # the same plan again
    assert verifier.verify("int3", sign_plan(dataclasses.replace(PLAN, green_s=9.0), key))[0] == REPLAYED
    assert verifier.verify("int3", sign_plan(dataclasses.replace(PLAN, decision_id=6), key))[0] == REPLAYED
    assert verifier.verify("int3", sign_plan(dataclasses.replace(PLAN, decision_id=8), key))[0] is None


def test_a_non_finite_green_is_signed_and_verified_like_any_other(keys):
    # authentication says who sent it; the executor still refuses the NaN
    key, verifier, _ = keys
    plan = through_the_wire(sign_plan(dataclasses.replace(PLAN, green_s=math.nan), key))
    assert verifier.verify("int3", plan)[0] is None


def test_rotation_accepts_the_previous_key_for_the_window_only(keys, tmp_path):
    old, verifier, clock = keys
    signer = KeyFile(tmp_path / "int3.key")
    new = write_plan_key(tmp_path / "int3.key")
    assert signer.reload() == new and signer.reload() is None
    clock.now = 100.0
    lines = verifier.reload()
    assert len(lines) == 1 and new.key_id in lines[0] and old.key_id in lines[0]
    plan = lambda d: dataclasses.replace(PLAN, decision_id=d)
    assert verifier.verify("int3", sign_plan(plan(1), old))[0] is None        # a signer that has not noticed yet
    assert verifier.verify("int3", sign_plan(plan(2), new))[0] is None
    clock.now = 129.0
    assert verifier.verify("int3", sign_plan(plan(3), old))[0] is None
    clock.now = 131.0
    assert verifier.verify("int3", sign_plan(plan(4), old))[0] == UNKNOWN_KEY
    assert verifier.verify("int3", sign_plan(plan(5), new))[0] is None


def test_a_signer_that_rotates_first_is_accepted_at_once(keys, tmp_path):
    _, verifier, _ = keys
    new = write_plan_key(tmp_path / "int3.key")           # the verifier has not looked yet
    reason, notes = verifier.verify("int3", sign_plan(PLAN, new))
    assert reason is None and len(notes) == 1 and new.key_id in notes[0]


def test_a_replacement_that_cannot_be_read_is_refused_and_the_key_stays(keys, tmp_path):
    key, verifier, _ = keys
    path = tmp_path / "int3.key"
    signer = KeyFile(path)
    write_plan_key(path)
    os.chmod(path, 0o644)
    lines = verifier.reload()
    assert len(lines) == 1 and str(path) in lines[0] and "mode 0644" in lines[0] and key.key_id in lines[0]
    assert verifier.verify("int3", sign_plan(PLAN, key))[0] is None
    with pytest.raises(PlanKeyError, match="mode 0644"):
        signer.reload()
    assert signer.key == key
