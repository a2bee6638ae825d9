"""The topics of an evaluation MCAP file, their JSON schemas, and JSON-safe values.

What each topic holds is described in :mod:`vlar_torchrl.evaluation.mcap_log`; the writer
registers each channel as ``_TOPICS`` says, and the readers
(:mod:`vlar_torchrl.evaluation.mcap_read`) find episodes on :data:`EPISODE_TOPIC`.
"""

from __future__ import annotations

import numpy as np
import torch
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from vlar_torchrl.search.contract import CHILD_FIELDS, ROOT_FIELDS

__all__ = [
    "CAMERA_TOPIC",
    "EPISODE_TOPIC",
    "GAP_NS",
    "SEARCH_CHILDREN_TOPIC",
    "SEARCH_IMAGINED_TOPIC",
    "SCENE_TOPIC",
    "SEARCH_TOPIC",
    "STEP_NS",
    "STEP_TOPIC",
    "TF_TOPIC",
    "WORLD_FRAME",
    "json_safe",
]


CAMERA_TOPIC = "/camera"
STEP_TOPIC = "/step"
EPISODE_TOPIC = "/episode"
SEARCH_TOPIC = "/search"
SEARCH_IMAGINED_TOPIC = "/search/imagined"
SEARCH_CHILDREN_TOPIC = "/search/children"
TF_TOPIC = "/tf"
SCENE_TOPIC = "/scene"
#: the fixed frame of the 3D scene: every pose of ``/tf`` is a child of it
WORLD_FRAME = "world"
STEP_NS = 12_500_000  # Meta-World's 80 Hz control step
GAP_NS = 500_000_000

_NUMBERS = {"type": "array", "items": {"type": "number"}}
_MAYBE_NUMBER = {"type": ["number", "null"]}
_JSON_TYPES = {torch.bool: "boolean", torch.int64: "integer", torch.float64: "number"}


def _record(title: str, properties: dict) -> dict:
    """The JSON schema of a record ``title``: it names its episode, then ``properties``."""
    names = {"episode": {"type": "string"}, "task": {"type": "string"}}
    names["episode_index"] = {"type": "integer"}
    return {"type": "object", "title": title, "properties": {**names, **properties}}


_STEP_SCHEMA = _record(
    "vlar.Step",
    {
        "step": {"type": "integer"},
        "state": _NUMBERS,
        "action": _NUMBERS,
        "reward": {"type": "number"},
        "success": {"type": "boolean"},
    },
)
_EPISODE_SCHEMA = _record(
    "vlar.EpisodeSummary",
    {
        "episode_seed": {"type": "integer"},
        "success": {"type": "boolean"},
        "length": {"type": "integer"},
        "return": {"type": "number"},
        "first_success_step": {"type": ["integer", "null"]},
        "policy": {"type": "string"},
    },
)
# the root and child numbers of a search record, named by SearchStats' fields
_ROOT = {f.record: {"type": _JSON_TYPES[f.dtype]} for f in ROOT_FIELDS}
# (one number per child)
_CHILD = {f.record: _MAYBE_NUMBER for f in CHILD_FIELDS if f.name != "child_action"}
_SEARCH_SCHEMA = _record(
    "vlar.Search",
    {
        "step": {"type": "integer"},
        "decision": {"type": ["integer", "null"]},
        "vla_action": _NUMBERS,
        "search_action": _NUMBERS,
        "executed_action": _NUMBERS,
        "chosen": _ROOT["chosen"],
        "chosen_q": _MAYBE_NUMBER,
        "chosen_value": _MAYBE_NUMBER,
        **{name: kind for name, kind in _ROOT.items() if name != "chosen"},
        "image_shape": {"type": ["array", "null"], "items": {"type": "integer"}},
        "children": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {"index": {"type": "integer"}, "action": _NUMBERS, **_CHILD},
            },
        },
    },
)
#: how each topic's channel is registered: ("json", JSON schema) or ("protobuf", message)
_TOPICS = {
    CAMERA_TOPIC: ("protobuf", CompressedImage),
    STEP_TOPIC: ("json", _STEP_SCHEMA),
    EPISODE_TOPIC: ("json", _EPISODE_SCHEMA),
    SEARCH_TOPIC: ("json", _SEARCH_SCHEMA),
    SEARCH_IMAGINED_TOPIC: ("protobuf", CompressedImage),
    SEARCH_CHILDREN_TOPIC: ("protobuf", CompressedImage),
    TF_TOPIC: ("protobuf", FrameTransforms),
    SCENE_TOPIC: ("protobuf", SceneUpdate),
}


def json_safe(value):
    """``value`` with non-finite floats as ``None`` (JSON has no NaN), in dicts and lists."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value
