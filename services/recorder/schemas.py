"""JSON Schemas of the recorded channels: the stack's own (from the msgspec types) and Foxglove's well-known ones.

MCAP channels carry ``jsonschema`` schemas. The stack's are generated from the message types with every
``$ref`` inlined, so a reader that does not follow references (some viewers) still sees every field.
The Foxglove schemas are written here from Foxglove's published field tables, for the subset of fields the
recorder fills; their names (``foxglove.FrameTransforms``, ``foxglove.SceneUpdate``) are what make Foxglove's
3D panel recognise them.
"""

from __future__ import annotations

import json
from functools import cache
from typing import Any

import msgspec

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
DIALECT = "https://json-schema.org/draft/2020-12/schema"


def _inline(node: Any, defs: dict[str, Any], stack: tuple[str, ...] = ()) -> Any:
    if isinstance(node, dict):
        ref = node.get("$ref")
        if isinstance(ref, str) and ref.startswith("#/$defs/"):
            name = ref.removeprefix("#/$defs/")
            if name in stack:  # a recursive type cannot be inlined; the stack has none, keep it honest anyway
                raise ValueError(f"recursive schema {name} cannot be inlined")
            extra = {k: v for k, v in node.items() if k != "$ref"}
            return {**_inline(defs[name], defs, (*stack, name)), **extra}
        return {k: _inline(v, defs, stack) for k, v in node.items()}
    if isinstance(node, list):
        return [_inline(v, defs, stack) for v in node]
    return node


@cache
def message_schema(message_type: type) -> bytes:
    """The JSON Schema of a msgspec message type, references inlined, as UTF-8 bytes."""
    raw = msgspec.json.schema(message_type)
    body = _inline(raw, raw.get("$defs", {}))
    body.pop("$defs", None)
    return json.dumps({"$schema": DIALECT, **body}, sort_keys=False).encode()


def _obj(properties: dict[str, Any], description: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {"type": "object", "properties": properties}
    if description:
        out["description"] = description
    return out


_NUMBER = {"type": "number"}
_TIME = _obj({"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
             "Timestamp (seconds and nanoseconds since the Unix epoch)")
_DURATION = _obj({"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}})
_VECTOR3 = _obj({"x": _NUMBER, "y": _NUMBER, "z": _NUMBER})
_QUATERNION = _obj({"x": _NUMBER, "y": _NUMBER, "z": _NUMBER, "w": _NUMBER})
_POSE = _obj({"position": _VECTOR3, "orientation": _QUATERNION})
_COLOR = _obj({"r": _NUMBER, "g": _NUMBER, "b": _NUMBER, "a": _NUMBER})
_ANY_LIST = {"type": "array", "items": {"type": "object"}}

FRAME_TRANSFORM = _obj({
    "timestamp": _TIME,
    "parent_frame_id": {"type": "string"},
    "child_frame_id": {"type": "string"},
    "translation": _VECTOR3,
    "rotation": _QUATERNION,
}, "The child frame's pose in the parent frame")

FRAME_TRANSFORMS_NAME = "foxglove.FrameTransforms"
FRAME_TRANSFORMS = {"$schema": DIALECT, "title": FRAME_TRANSFORMS_NAME, **_obj(
    {"transforms": {"type": "array", "items": FRAME_TRANSFORM}}, "Transforms between frames at one instant")}

_SPHERE = _obj({"pose": _POSE, "size": _VECTOR3, "color": _COLOR})
_CUBE = _obj({"pose": _POSE, "size": _VECTOR3, "color": _COLOR})
_CYLINDER = _obj({"pose": _POSE, "size": _VECTOR3, "bottom_scale": _NUMBER, "top_scale": _NUMBER, "color": _COLOR})
_ARROW = _obj({"pose": _POSE, "shaft_length": _NUMBER, "shaft_diameter": _NUMBER, "head_length": _NUMBER,
               "head_diameter": _NUMBER, "color": _COLOR})
_KEY_VALUE = _obj({"key": {"type": "string"}, "value": {"type": "string"}})
_LINE = _obj({
    "type": {"type": "integer", "enum": [0, 1, 2], "description": "0 line strip, 1 line loop, 2 line list"},
    "pose": _POSE,
    "thickness": _NUMBER,
    "scale_invariant": {"type": "boolean"},
    "points": {"type": "array", "items": _VECTOR3},
    "color": _COLOR,
    "colors": {"type": "array", "items": _COLOR},
    "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}},
})
_ENTITY = _obj({
    "timestamp": _TIME,
    "frame_id": {"type": "string"},
    "id": {"type": "string"},
    "lifetime": _DURATION,
    "frame_locked": {"type": "boolean"},
    "metadata": {"type": "array", "items": _KEY_VALUE},
    "arrows": {"type": "array", "items": _ARROW},
    "cubes": {"type": "array", "items": _CUBE},
    "spheres": {"type": "array", "items": _SPHERE},
    "cylinders": {"type": "array", "items": _CYLINDER},
    "lines": {"type": "array", "items": _LINE},
    "triangles": _ANY_LIST,
    "texts": _ANY_LIST,
    "models": _ANY_LIST,
})
SCENE_UPDATE_NAME = "foxglove.SceneUpdate"
SCENE_UPDATE = {"$schema": DIALECT, "title": SCENE_UPDATE_NAME, **_obj(
    {"deletions": _ANY_LIST, "entities": {"type": "array", "items": _ENTITY}}, "Entities to add or replace in a 3D scene")}


LOG_NAME = "foxglove.Log"
LOG = {"$schema": DIALECT, "title": LOG_NAME, **_obj({
    "timestamp": _TIME,
    "level": {"type": "integer", "enum": [0, 1, 2, 3, 4, 5], "description": "0 unknown, 1 debug, 2 info, 3 warning, "
              "4 error, 5 fatal"},
    "message": {"type": "string"},
    "name": {"type": "string", "description": "Process or node name"},
    "file": {"type": "string"},
    "line": {"type": "integer", "minimum": 0},
}, "A log message")}


def foxglove_schema(name: str) -> bytes:
    """The schema bytes of one of the Foxglove schemas the recorder writes."""
    return json.dumps({FRAME_TRANSFORMS_NAME: FRAME_TRANSFORMS, SCENE_UPDATE_NAME: SCENE_UPDATE, LOG_NAME: LOG}[name]).encode()
