"""The 3D scene of an evaluation log: poses as ``foxglove.FrameTransforms``, markers as
``foxglove.SceneUpdate``.

A benchmark that knows where things are in its state gives ``scene_poses(task, states)
-> {frame: [T, 7]}`` (position ``x, y, z``, then a unit quaternion ``x, y, z, w``, in
metres in :data:`~.mcap_topics.WORLD_FRAME`); Meta-World's are the hand, the object and
the goal (:func:`envs.metaworld_scene.scene_poses`). The log writes, at every step, one
``/tf`` message with the pose of each frame, and at an episode's first step one ``/scene``
message: a sphere and a label per frame, locked to it, so Foxglove's 3D panel (display
frame ``world``) shows them moving with the episode.

Examples:
    >>> import numpy as np
    >>> poses = {"hand": np.array([[0.0, 0.6, 0.2, 0.0, 0.0, 0.0, 1.0]])}
    >>> [t.child_frame_id for t in frame_transforms(poses, 0, 1_000).transforms]
    ['hand']
    >>> [e.id for e in scene_entities(poses, 1_000).entities]
    ['hand']
"""

from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive

from .mcap_topics import WORLD_FRAME

__all__ = ["check_poses", "frame_transforms", "scene_entities"]

_MARKER_SIZE = 0.04  # metres: about a Meta-World object
_PALETTE = ((0.35, 0.55, 0.95), (0.95, 0.55, 0.15), (0.2, 0.8, 0.35), (0.8, 0.3, 0.8))


def check_poses(poses: dict, steps: int) -> dict[str, np.ndarray]:
    """``poses`` as float64 arrays ``[steps, 7]``, or a ``ValueError`` naming the frame."""
    checked = {}
    for frame, value in poses.items():
        array = np.asarray(value, dtype=np.float64)
        if array.shape != (steps, 7) or not np.isfinite(array).all():
            raise ValueError(
                f"scene pose of frame {frame!r} must be finite [{steps}, 7] (x, y, z, qx, "
                f"qy, qz, qw per step), got shape {tuple(array.shape)}"
            )
        checked[str(frame)] = array
    return checked


def frame_transforms(poses: dict[str, np.ndarray], t: int, stamp_ns: int) -> FrameTransforms:
    """The pose of every frame at step ``t``, as children of ``world``."""
    message = FrameTransforms()
    for frame, pose in poses.items():
        transform = message.transforms.add(parent_frame_id=WORLD_FRAME, child_frame_id=frame)
        transform.timestamp.FromNanoseconds(stamp_ns)
        x, y, z, qx, qy, qz, qw = (float(v) for v in pose[t])
        transform.translation.x, transform.translation.y, transform.translation.z = x, y, z
        rotation = transform.rotation
        rotation.x, rotation.y, rotation.z, rotation.w = qx, qy, qz, qw
    return message


def scene_entities(poses: dict[str, np.ndarray], stamp_ns: int) -> SceneUpdate:
    """A sphere and a name label locked to each frame (they follow ``/tf``)."""
    update = SceneUpdate()
    for i, frame in enumerate(poses):
        r, g, b = _PALETTE[i % len(_PALETTE)]
        entity = SceneEntity(frame_id=frame, id=frame, frame_locked=True)
        entity.timestamp.FromNanoseconds(stamp_ns)
        sphere = SpherePrimitive(color=Color(r=r, g=g, b=b, a=0.8))
        sphere.size.x = sphere.size.y = sphere.size.z = _MARKER_SIZE
        sphere.pose.orientation.w = 1.0
        entity.spheres.append(sphere)
        label = TextPrimitive(text=frame, billboard=True, font_size=14, scale_invariant=True)
        label.color.r = label.color.g = label.color.b = label.color.a = 1.0
        label.pose.position.z = _MARKER_SIZE
        label.pose.orientation.w = 1.0
        entity.texts.append(label)
        update.entities.append(entity)
    return update
