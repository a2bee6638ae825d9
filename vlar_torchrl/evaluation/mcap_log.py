"""Evaluation episodes as MCAP files that Foxglove opens.

Topics:

* ``/camera`` - ``foxglove.CompressedImage`` (PNG) of every step, Foxglove-native;
* ``/step`` - JSON (with a JSON schema): episode id, task, step, state, action, reward,
  success;
* ``/episode`` - JSON, one summary per episode, written last (task, index, layout seed,
  success, length, return, first success step, policy);
* ``/search`` - JSON (schema ``vlar.Search``), one per step where the reasoner searched,
  at that step's time: the VLA's proposal (``vla_action``), the search's choice
  (``search_action``), the executed action (``executed_action``, eq. 1), ``chosen``,
  ``chosen_q``, ``chosen_value``, ``fallback``, ``expansions``, the timings, and
  ``children`` (index, action, Q, count, visits, value, log prior of every root child),
  see :func:`~vlar_torchrl.evaluation.search_log.search_records`;
* ``/search/imagined`` - ``foxglove.CompressedImage`` (PNG): the imagined frame of the
  chosen child (enlarged by a whole factor), its Q and value written under it, where the
  world model imagines frames (an image world model, a rendering simulator);
* ``/search/children`` - ``foxglove.CompressedImage`` (PNG): every root child's imagined
  frame side by side with its index, Q and value, the chosen one framed in orange and
  marked ``*`` (with ``MCTSConfig(record_images="children")``);
* ``/tf`` - ``foxglove.FrameTransforms``, every step: the poses of the benchmark's scene
  frames (Meta-World: ``hand``, ``object``, ``goal``) under ``world``;
* ``/scene`` - ``foxglove.SceneUpdate``, at each episode's first step: a labelled sphere
  locked to each scene frame (:mod:`~vlar_torchrl.evaluation.mcap_scene`).

In Foxglove (the paper's Fig. 4 for any step of any episode): open the file and import
the layout ``docs/foxglove-layout.json`` (Layouts -> Import from file). It holds an Image
panel on ``/camera`` (what happened), one on ``/search/imagined`` (what the search
expected) and one on ``/search/children`` (the alternatives), a Plot of
``/search.children[:].q`` against the child index (the Q of each child at the current
step), a Plot of ``/search.chosen_q`` and ``/step.reward`` against time, a 3D panel of
``/tf`` and ``/scene`` in the ``world`` frame, and a Raw Messages panel on ``/search``;
scrub the timeline to a step.

The timeline starts at the wall-clock time the file was created (``start_ns``), and
episodes lie one after another on it at the benchmark's control rate (``step_ns``;
Meta-World's 80 Hz by default), with half a second between episodes: a step's time is
*simulated* time from the run's start, not the moment a worker computed it (episodes run
out of order, in parallel, and are written in order). A resumed file keeps its times and
continues after its last episode. Every finished episode is flushed as whole chunks and
fsynced, so a run killed halfway leaves a file whose records up to the last summary are
complete: :func:`read_episodes` and :class:`EpisodeLogWriter` with ``resume=True`` read
such a file (a killed file has no index at its end; Foxglove still opens it by scanning,
and resuming rewrites it whole, with an index).

**Damage.** A killed run leaves a file cut inside its last record, and nothing else wrong;
anything else is damage: a chunk or data-section CRC mismatch, a record that does not
parse, an unknown record, a file that ends with a footer (it was closed) but does not read
through to it, an index (summary) CRC mismatch, or fewer finished episodes than the
``results.json`` beside the file counts (a finished run cut short). :func:`check_log` tells
them apart; :class:`EpisodeLogWriter` refuses to resume a damaged file
(:class:`DamagedLogError`), since resuming would quietly run again every episode that the
damage hides.

Examples:
    >>> import tempfile, pathlib
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "run.mcap"
    >>> with EpisodeLogWriter(path) as log:
    ...     log.write_summary({"episode": "reach-v3/0", "task": "reach-v3", "success": True})
    >>> [e["episode"] for e in read_episodes(path)]
    ['reach-v3/0']
"""

from __future__ import annotations

import io
import json
import os
import time
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema as register_protobuf_schema

from .mcap_read import (  # re-exported: reading logs lives there
    DamagedLogError,
    LogCheck,
    _complete,
    _scan,
    check_log,
    damaged_resume_message,
    iter_complete_messages,
    read_episodes,
    read_log,
    recorded_episodes,
)
from .mcap_scene import check_poses, frame_transforms, scene_entities
from .mcap_topics import (
    _TOPICS,
    CAMERA_TOPIC,
    EPISODE_TOPIC,
    GAP_NS,
    SCENE_TOPIC,
    SEARCH_CHILDREN_TOPIC,
    SEARCH_IMAGINED_TOPIC,
    SEARCH_TOPIC,
    STEP_NS,
    STEP_TOPIC,
    TF_TOPIC,
    json_safe,
)
from .search_log import children_view, imagined_view

__all__ = [
    "CAMERA_TOPIC",
    "EPISODE_TOPIC",
    "DamagedLogError",
    "LogCheck",
    "SEARCH_CHILDREN_TOPIC",
    "SEARCH_IMAGINED_TOPIC",
    "SCENE_TOPIC",
    "SEARCH_TOPIC",
    "STEP_TOPIC",
    "TF_TOPIC",
    "EpisodeLogWriter",
    "check_log",
    "iter_complete_messages",
    "json_safe",
    "read_episodes",
    "read_log",
    "recorded_episodes",
]


class EpisodeLogWriter:
    """Writes evaluation episodes to an MCAP file, one flushed block per episode.

    Args:
        path: the ``.mcap`` file.
        resume: if the file exists, keep its finished episodes and append after them
            (the file is rewritten once, without the unfinished episode). Without
            ``resume`` an existing file is an error, so nothing is ever overwritten. A
            damaged file (see :func:`check_log`) is not resumed: :class:`DamagedLogError`.
        metadata: strings stored as MCAP metadata ``vlar`` (e.g. the run's config).
        start_ns: the time of a new file's first message (nanoseconds since the Unix
            epoch); ``None``: the wall clock now. A resumed file keeps its own times.
        step_ns: the time between two steps of an episode (the benchmark's control
            period; Meta-World's 80 Hz by default).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        resume: bool = False,
        metadata: dict | None = None,
        start_ns: int | None = None,
        step_ns: int = STEP_NS,
    ):
        self.path = Path(path)
        if step_ns <= 0:
            raise ValueError(f"step_ns must be positive, got {step_ns}")
        self.step_ns = int(step_ns)
        kept = []
        if self.path.exists():
            if not resume:
                raise FileExistsError(
                    f"{self.path} exists; pass resume=True to continue it, or choose another path"
                )
            scan = _scan(self.path)
            kept = _complete(scan)
            if scan.damage is not None:
                summaries = [json.loads(m.data) for t, m in kept if t == EPISODE_TOPIC]
                check = LogCheck(self.path, summaries, scan.closed, scan.damage)
                raise DamagedLogError(damaged_resume_message(check))
        tmp = self.path.with_suffix(self.path.suffix + ".tmp")
        self._file = open(tmp, "wb")
        # the data-section CRC lets a reader tell a damaged closed file from a whole one
        self._writer = Writer(self._file, compression=CompressionType.ZSTD, enable_data_crcs=True)
        self._writer.start(profile="", library="vlar-torchrl")
        if metadata:
            self._writer.add_metadata("vlar", {k: str(v) for k, v in metadata.items()})
        self._protobuf_schemas = {}  # message class -> schema id, registered on first use
        self._channels = {}  # registered on first use, from _TOPICS
        for topic in (CAMERA_TOPIC, STEP_TOPIC, EPISODE_TOPIC):
            self._channel(topic)
        self._next_start_ns = time.time_ns() if start_ns is None else int(start_ns)
        if kept:
            self._next_start_ns = 0
        for topic, message in kept:
            self._add(topic, message.log_time, message.data)
            self._next_start_ns = max(self._next_start_ns, message.log_time + GAP_NS)
        self._sync()
        os.replace(tmp, self.path)  # the open handle keeps writing to the renamed file

    def _json_channel(self, topic: str, schema: dict) -> int:
        schema_id = self._writer.register_schema(
            schema["title"], "jsonschema", json.dumps(schema).encode()
        )
        return self._writer.register_channel(topic, "json", schema_id)

    def _channel(self, topic: str) -> int:
        if topic not in self._channels:
            if topic not in _TOPICS:
                raise ValueError(
                    f"{self.path} holds messages on {topic!r}, which this version of vlar "
                    f"does not write (it knows {sorted(_TOPICS)}); resume it with the "
                    "version that wrote it, or start a new file"
                )
            kind, schema = _TOPICS[topic]
            if kind == "json":
                self._channels[topic] = self._json_channel(topic, schema)
            else:
                if schema not in self._protobuf_schemas:
                    self._protobuf_schemas[schema] = register_protobuf_schema(self._writer, schema)
                self._channels[topic] = self._writer.register_channel(
                    topic, "protobuf", self._protobuf_schemas[schema]
                )
        return self._channels[topic]

    def _add(self, topic: str, log_time: int, data: bytes) -> None:
        self._writer.add_message(self._channel(topic), log_time, data, log_time)

    def _add_image(self, topic: str, log_time: int, frame_id: str, pixels: np.ndarray) -> None:
        """``pixels`` ``[H, W, 3]`` uint8 as a PNG ``foxglove.CompressedImage``."""
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(pixels)).save(buf, format="PNG", compress_level=1)
        msg = CompressedImage(frame_id=frame_id, data=buf.getvalue(), format="png")
        msg.timestamp.FromNanoseconds(log_time)
        self._add(topic, log_time, msg.SerializeToString())

    def _sync(self) -> None:
        self._writer.flush()
        os.fsync(self._file.fileno())

    def write_episode(
        self,
        summary: dict,
        states: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        successes: np.ndarray,
        images: np.ndarray | None = None,
        search: list[dict] | None = None,
        poses: dict[str, np.ndarray] | None = None,
    ) -> None:
        """Log one finished episode of ``T`` steps, then its summary, and flush to disk.

        Args:
            summary: the ``/episode`` message (must hold ``episode`` and ``task``).
            states: ``[T, S]`` observed state at each step.
            actions: ``[T, A]`` action taken at each step.
            rewards, successes: ``[T]`` reward and success after each step.
            images: ``[T, 3, H, W]`` uint8 camera frame at each step, or ``None``.
            search: the reasoner's searches of the episode
                (:func:`~vlar_torchrl.evaluation.search_log.search_records`), written to
                ``/search``, ``/search/imagined`` and ``/search/children`` at the time of
                their step; ``None`` or ``[]`` for a policy that does not search.
            poses: ``{frame: [T, 7]}`` scene poses (position, unit quaternion ``x, y, z,
                w``; the benchmark's ``scene_poses``), written to ``/tf`` every step and
                as markers to ``/scene``; ``None`` or ``{}``: no scene.
        """
        poses = check_poses(poses or {}, len(actions))
        start = self._next_start_ns
        by_step = {}
        for record in search or []:
            step = int(record["step"])
            if not 0 <= step < len(actions) or step in by_step:
                problem = "twice" if step in by_step else f"in an episode of {len(actions)} steps"
                raise ValueError(
                    f"search record of step {step} {problem}; pass the records of this "
                    "episode's own trajectory (search_records(trajectory))"
                )
            by_step[step] = record
        for t in range(len(actions)):
            stamp = start + t * self.step_ns
            step = {
                "episode": summary["episode"],
                "task": summary["task"],
                "episode_index": summary.get("episode_index", 0),
                "step": t,
                "state": [float(x) for x in states[t]],
                "action": [float(x) for x in actions[t]],
                "reward": float(rewards[t]),
                "success": bool(successes[t]),
            }
            self._add(STEP_TOPIC, stamp, json.dumps(step).encode())
            if images is not None:
                self._add_image(CAMERA_TOPIC, stamp, "camera", images[t].transpose(1, 2, 0))
            if poses:
                if t == 0:
                    scene = scene_entities(poses, stamp).SerializeToString()
                    self._add(SCENE_TOPIC, stamp, scene)
                self._add(TF_TOPIC, stamp, frame_transforms(poses, t, stamp).SerializeToString())
            if t in by_step:
                self._write_search(summary, by_step[t], stamp)
        end = start + max(len(actions) - 1, 0) * self.step_ns
        self.write_summary(summary, log_time=end)

    def _write_search(self, summary: dict, record: dict, stamp: int) -> None:
        chosen, children = int(record["chosen"]), record["children"]
        picked = children[chosen] if 0 <= chosen < len(children) else None
        imagined = record.get("imagined")
        message = {
            "episode": summary["episode"],
            "task": summary["task"],
            "episode_index": summary.get("episode_index", 0),
            **{k: v for k, v in record.items() if k not in ("imagined", "children_images")},
            "chosen_q": None if picked is None else picked["q"],
            "chosen_value": None if picked is None else picked["value"],
            "image_shape": None if imagined is None else [int(x) for x in imagined.shape],
        }
        self._add(SEARCH_TOPIC, stamp, json.dumps(json_safe(message)).encode())
        if imagined is not None:
            self._add_image(SEARCH_IMAGINED_TOPIC, stamp, "imagined", imagined_view(record))
        if record.get("children_images") is not None and children:
            self._add_image(SEARCH_CHILDREN_TOPIC, stamp, "children", children_view(record))

    def write_summary(self, summary: dict, log_time: int | None = None) -> None:
        """Write one ``/episode`` message and flush everything to disk."""
        stamp = self._next_start_ns if log_time is None else log_time
        self._add(EPISODE_TOPIC, stamp, json.dumps(summary).encode())
        self._next_start_ns = stamp + GAP_NS
        self._sync()

    def close(self) -> None:
        if self._file.closed:
            return
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> EpisodeLogWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
