"""Evaluation episodes as MCAP files that Foxglove opens.

Topics:

* ``/camera`` - ``foxglove.CompressedImage`` (PNG) of every step, Foxglove-native;
* ``/step`` - JSON (with a JSON schema): episode id, task, step, state, action, reward,
  success;
* ``/episode`` - JSON, one summary per episode, written last (task, index, layout seed,
  success, length, return, first success step, policy).

Episodes lie one after another on the timeline at Meta-World's control rate (80 Hz), with
half a second between episodes. Every finished episode is flushed as whole chunks and
fsynced, so a run killed halfway leaves a file whose records up to the last summary are
complete: :func:`read_episodes` and :class:`EpisodeLogWriter` with ``resume=True`` read
such a file (a killed file has no index at its end; Foxglove still opens it by scanning,
and resuming rewrites it whole, with an index).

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
import struct
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema as register_protobuf_schema

__all__ = [
    "CAMERA_TOPIC",
    "EPISODE_TOPIC",
    "STEP_TOPIC",
    "EpisodeLogWriter",
    "iter_complete_messages",
    "read_episodes",
]

CAMERA_TOPIC = "/camera"
STEP_TOPIC = "/step"
EPISODE_TOPIC = "/episode"
STEP_NS = 12_500_000  # Meta-World's 80 Hz control step
GAP_NS = 500_000_000

_STEP_SCHEMA = {
    "type": "object",
    "title": "vlar.Step",
    "properties": {
        "episode": {"type": "string"},
        "task": {"type": "string"},
        "episode_index": {"type": "integer"},
        "step": {"type": "integer"},
        "state": {"type": "array", "items": {"type": "number"}},
        "action": {"type": "array", "items": {"type": "number"}},
        "reward": {"type": "number"},
        "success": {"type": "boolean"},
    },
}
_EPISODE_SCHEMA = {
    "type": "object",
    "title": "vlar.EpisodeSummary",
    "properties": {
        "episode": {"type": "string"},
        "task": {"type": "string"},
        "episode_index": {"type": "integer"},
        "episode_seed": {"type": "integer"},
        "success": {"type": "boolean"},
        "length": {"type": "integer"},
        "return": {"type": "number"},
        "first_success_step": {"type": ["integer", "null"]},
        "policy": {"type": "string"},
    },
}


def _records_until_damage(path: Path):
    """(schemas, channels, messages) of a possibly truncated file, in file order."""
    schemas, channels, messages = {}, {}, []
    with open(path, "rb") as f:
        reader = NonSeekingReader(f, validate_crcs=True)
        try:
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                schemas.setdefault(schema.id, schema)
                channels.setdefault(channel.id, channel)
                messages.append((channel.id, message))
        except (McapError, ValueError, EOFError, OSError, struct.error):
            pass  # a killed run: everything before the damaged record is kept
    return schemas, channels, messages


def iter_complete_messages(path: str | os.PathLike):
    """``(topic, message)`` of every finished episode, even in a file whose run was killed.

    Messages after the last ``/episode`` summary belong to an unfinished episode and are
    dropped.
    """
    path = Path(path)
    _, channels, messages = _records_until_damage(path)
    last = max(
        (i for i, (cid, _) in enumerate(messages) if channels[cid].topic == EPISODE_TOPIC),
        default=-1,
    )
    for cid, message in messages[: last + 1]:
        yield channels[cid].topic, message


def read_episodes(path: str | os.PathLike) -> list[dict]:
    """The summaries of all finished episodes in an evaluation MCAP file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no MCAP file at {path}")
    return [
        json.loads(m.data) for topic, m in iter_complete_messages(path) if topic == EPISODE_TOPIC
    ]


class EpisodeLogWriter:
    """Writes evaluation episodes to an MCAP file, one flushed block per episode.

    Args:
        path: the ``.mcap`` file.
        resume: if the file exists, keep its finished episodes and append after them
            (the file is rewritten once, without the unfinished episode). Without
            ``resume`` an existing file is an error, so nothing is ever overwritten.
        metadata: strings stored as MCAP metadata ``vlar`` (e.g. the run's config).
    """

    def __init__(
        self, path: str | os.PathLike, *, resume: bool = False, metadata: dict | None = None
    ):
        self.path = Path(path)
        kept = []
        if self.path.exists():
            if not resume:
                raise FileExistsError(
                    f"{self.path} exists; pass resume=True to continue it, or choose another path"
                )
            kept = list(iter_complete_messages(self.path))
        tmp = self.path.with_suffix(self.path.suffix + ".tmp")
        self._file = open(tmp, "wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="vlar-torchrl")
        if metadata:
            self._writer.add_metadata("vlar", {k: str(v) for k, v in metadata.items()})
        image_schema = register_protobuf_schema(self._writer, CompressedImage)
        self._channels = {
            CAMERA_TOPIC: self._writer.register_channel(CAMERA_TOPIC, "protobuf", image_schema),
            STEP_TOPIC: self._json_channel(STEP_TOPIC, _STEP_SCHEMA),
            EPISODE_TOPIC: self._json_channel(EPISODE_TOPIC, _EPISODE_SCHEMA),
        }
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

    def _add(self, topic: str, log_time: int, data: bytes) -> None:
        self._writer.add_message(self._channels[topic], log_time, data, log_time)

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
    ) -> None:
        """Log one finished episode of ``T`` steps, then its summary, and flush to disk.

        Args:
            summary: the ``/episode`` message (must hold ``episode`` and ``task``).
            states: ``[T, S]`` observed state at each step.
            actions: ``[T, A]`` action taken at each step.
            rewards, successes: ``[T]`` reward and success after each step.
            images: ``[T, 3, H, W]`` uint8 camera frame at each step, or ``None``.
        """
        from PIL import Image

        start = self._next_start_ns
        for t in range(len(actions)):
            stamp = start + t * STEP_NS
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
                buf = io.BytesIO()
                Image.fromarray(np.ascontiguousarray(images[t].transpose(1, 2, 0))).save(
                    buf, format="PNG", compress_level=1
                )
                msg = CompressedImage(frame_id="camera", data=buf.getvalue(), format="png")
                msg.timestamp.FromNanoseconds(stamp)
                self._add(CAMERA_TOPIC, stamp, msg.SerializeToString())
        end = start + max(len(actions) - 1, 0) * STEP_NS
        self.write_summary(summary, log_time=end)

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
