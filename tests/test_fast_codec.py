"""The RobotState decode path: no walk over the decoded lists, and still no non-finite number gets through.

JSON itself has no NaN or infinity; what a sender can write is a non-standard literal or a number beyond
the double range. Each spelling, at each kind of place in a state (a joint vector, a nested pose, a scalar),
is rejected by ``decode`` with a reason naming the place or the byte.
"""

from __future__ import annotations

import json

import msgspec
import pytest

from common import codec
from common.codec import InvalidMessage, check_finite, decode, encode
from common.messages import Pose, RobotState, WrenchCommand

STATE = RobotState(q_rad=[0.1] * 7, dq_rad_s=[0.0] * 7, tau_measured_nm=[1.0] * 7, tau_commanded_nm=[0.0] * 7,
                   tau_external_nm=[0.0] * 7, pose_flange_base=Pose([0.5, 0.0, 0.5], [0.0, 0.0, 1.0, 0.0]),
                   pose_tool_base=Pose([0.5, 0.0, 0.4], [0.0, 0.0, 1.0, 0.0]), seq=3, stamp_ns=3_000_000)
SPELLINGS = ["NaN", "-NaN", "nan", "Infinity", "-Infinity", "inf", "1e999", "-1e999", "1.8e308", "1" + "0" * 400]
PLACES = {  # (field path in the JSON object, the path msgspec names when the number is out of range)
    "joint vector": (("q_rad", 3), "$.q_rad[3]"),
    "nested pose": (("pose_tool_base", "quat_wxyz", 0), "$.pose_tool_base.quat_wxyz[0]"),
    "scalar": (("sample_time_s",), "$.sample_time_s"),
}


def _with(number: str, path: tuple) -> bytes:
    """The state's JSON with the value at ``path`` replaced by the literal text ``number``."""
    obj = json.loads(encode(STATE))
    target = obj
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = "@@"
    return json.dumps(obj).replace('"@@"', number).encode()


def test_the_decoder_rejects_non_finite_numbers_itself():
    assert codec.JSON_DECODE_REJECTS_NON_FINITE  # so decode does not walk the message afterwards


@pytest.mark.parametrize("place", PLACES)
@pytest.mark.parametrize("number", SPELLINGS)
def test_every_non_finite_spelling_is_rejected_where_it_stands(number, place):
    path, named = PLACES[place]
    payload = _with(number, path)
    with pytest.raises(InvalidMessage) as err:
        decode(payload, RobotState)
    text = str(err.value)
    assert "RobotState" in text
    assert named in text or "malformed JSON" in text  # out of range: the field; a bad literal: the byte


def test_a_finite_state_round_trips_exactly():
    assert encode(decode(encode(STATE), RobotState)) == encode(STATE)
    big = _with("1.7976931348623157e308", PLACES["scalar"][0])  # the largest double is finite
    assert decode(big, RobotState).sample_time_s == 1.7976931348623157e308


def test_check_finite_names_the_field_of_a_message_built_in_python():
    bad = msgspec.structs.replace(STATE, pose_tool_base=Pose([0.5, float("nan"), 0.4], [1.0, 0.0, 0.0, 0.0]))
    with pytest.raises(InvalidMessage, match=r"non-finite number at `\$\.pose_tool_base\.position_m\[1\]`"):
        check_finite(bad)
    with pytest.raises(InvalidMessage, match=r"`\$\.wrench\[5\]`"):
        check_finite(WrenchCommand(wrench=[0.0] * 5 + [float("-inf")]))


def test_check_finite_passes_finite_messages_that_spell_null_or_hold_none():
    check_finite(WrenchCommand(wrench=[0.0] * 6, source="null"))  # "null" in a string is not a number
    check_finite(STATE)  # fri = None encodes as null: walked, and nothing non-finite found
