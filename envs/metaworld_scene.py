"""The poses of Meta-World's hand, object and goal, read from the 39-D state.

Meta-World's observation (``("observation", "state")``) holds the hand position
``[0:3]``, the gripper opening ``[3]``, the first object's position ``[4:7]`` and
quaternion ``[7:11]``, a second object ``[11:18]``, the previous frame's copy of these
``[18:36]`` and the goal position ``[36:39]``. :func:`scene_poses` turns a trajectory of
such states into poses of named frames (what the evaluation log writes as
``foxglove.FrameTransform`` for Foxglove's 3D panel, :mod:`vlar_torchrl.evaluation.mcap_log`).

Meta-World writes the object's quaternion in one of two orders, depending on the task:
22 tasks build it with SciPy's ``Rotation.as_quat()`` (scalar last), 20 copy MuJoCo's
``xquat`` (scalar first), and 8 write a constant (``[1, 0, 0, 0]``, or zeros for "no
object orientation"). Nothing in the observation says which, so :func:`quaternion_order`
reads it from the task's ``_get_quat_objects`` (hand-written: neither Meta-World nor
MuJoCo exposes it).

Examples:
    >>> import numpy as np
    >>> state = np.zeros((2, 39)); state[:, 0:3] = [0.0, 0.6, 0.2]; state[:, 36:39] = 0.1
    >>> poses = scene_poses("reach-v3", state)
    >>> sorted(poses), poses["hand"].shape
    (['goal', 'hand', 'object'], (2, 7))
    >>> poses["object"][0, 3:].tolist()  # a zero quaternion means no orientation
    [0.0, 0.0, 0.0, 1.0]
"""

from __future__ import annotations

import functools
import inspect

import numpy as np

__all__ = ["SCENE_FRAMES", "quaternion_order", "scene_poses"]

#: the frames :func:`scene_poses` gives, each a child of ``"world"``
SCENE_FRAMES = ("hand", "object", "goal")


@functools.lru_cache(maxsize=None)
def quaternion_order(task: str) -> str:
    """``"xyzw"`` or ``"wxyz"``: the order of the object quaternion in ``task``'s state."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    from .tasks import resolve_tasks

    (name,) = resolve_tasks(task)
    source = inspect.getsource(ALL_V3_ENVIRONMENTS[name]._get_quat_objects)
    return "xyzw" if "as_quat" in source else "wxyz"


def _unit_xyzw(quat: np.ndarray, order: str) -> np.ndarray:
    """``[T, 4]`` quaternions in ``order`` as unit quaternions ``x, y, z, w``."""
    q = quat if order == "xyzw" else quat[:, [1, 2, 3, 0]]
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    identity = np.array([0.0, 0.0, 0.0, 1.0])
    return np.where(norm > 1e-6, q / np.maximum(norm, 1e-12), identity)


def scene_poses(task: str, states: np.ndarray) -> dict[str, np.ndarray]:
    """The poses of the hand, the object and the goal along a trajectory.

    Args:
        task: the Meta-World task (it fixes the quaternion order).
        states: ``[T, 39]`` states (``("observation", "state")``).

    Returns:
        ``{frame: [T, 7]}`` for each of :data:`SCENE_FRAMES`: position ``x, y, z`` (metres,
        in the world frame) then unit quaternion ``x, y, z, w`` (the hand and the goal
        carry no orientation in the state, so theirs is the identity).
    """
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != 39:
        raise ValueError(
            f"Meta-World states are [T, 39], got shape {tuple(states.shape)}; pass the "
            "episode's ('observation', 'state') values"
        )
    identity = np.tile([0.0, 0.0, 0.0, 1.0], (len(states), 1))
    return {
        "hand": np.concatenate([states[:, 0:3], identity], axis=1),
        "object": np.concatenate(
            [states[:, 4:7], _unit_xyzw(states[:, 7:11], quaternion_order(task))], axis=1
        ),
        "goal": np.concatenate([states[:, 36:39], identity], axis=1),
    }
