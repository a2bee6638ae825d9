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
  marked ``*`` (with ``MCTSConfig(record_images="children")``).

In Foxglove (the paper's Fig. 4 for any step of any episode): open the file, add an
Image panel on ``/camera`` (what happened), one on ``/search/imagined`` (what the search
expected) and one on ``/search/children`` (the alternatives), a Plot panel of
``/search.children[:].q`` with the x axis set to the index (the Q of each child at the
current step; ``/search.chosen_q`` against time for the whole run), and a Raw Messages
panel on ``/search`` and ``/step``; scrub the timeline to a step.

Episodes lie one after another on the timeline at Meta-World's control rate (80 Hz), with
half a second between episodes. Every finished episode is flushed as whole chunks and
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
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema as register_protobuf_schema

from .search_log import children_view, imagined_view

__all__ = [
    "CAMERA_TOPIC",
    "EPISODE_TOPIC",
    "DamagedLogError",
    "LogCheck",
    "SEARCH_CHILDREN_TOPIC",
    "SEARCH_IMAGINED_TOPIC",
    "SEARCH_TOPIC",
    "STEP_TOPIC",
    "EpisodeLogWriter",
    "check_log",
    "iter_complete_messages",
    "json_safe",
    "read_episodes",
    "read_log",
    "recorded_episodes",
]

CAMERA_TOPIC = "/camera"
STEP_TOPIC = "/step"
EPISODE_TOPIC = "/episode"
SEARCH_TOPIC = "/search"
SEARCH_IMAGINED_TOPIC = "/search/imagined"
SEARCH_CHILDREN_TOPIC = "/search/children"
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
_NUMBERS = {"type": "array", "items": {"type": "number"}}
_MAYBE_NUMBER = {"type": ["number", "null"]}
_SEARCH_SCHEMA = {
    "type": "object",
    "title": "vlar.Search",
    "properties": {
        "episode": {"type": "string"},
        "task": {"type": "string"},
        "episode_index": {"type": "integer"},
        "step": {"type": "integer"},
        "decision": {"type": ["integer", "null"]},
        "vla_action": _NUMBERS,
        "search_action": _NUMBERS,
        "executed_action": _NUMBERS,
        "chosen": {"type": "integer"},
        "chosen_q": _MAYBE_NUMBER,
        "chosen_value": _MAYBE_NUMBER,
        "fallback": {"type": "boolean"},
        "expansions": {"type": "integer"},
        "time_s": {"type": "number"},
        "model_time_s": {"type": "number"},
        "value_time_s": {"type": "number"},
        "image_shape": {"type": ["array", "null"], "items": {"type": "integer"}},
        "children": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "index": {"type": "integer"},
                    "action": _NUMBERS,
                    "q": _MAYBE_NUMBER,
                    "count": _MAYBE_NUMBER,
                    "visits": _MAYBE_NUMBER,
                    "value": _MAYBE_NUMBER,
                    "log_prior": _MAYBE_NUMBER,
                },
            },
        },
    },
}
#: how each topic's channel is registered: ("json", schema) or ("image", None)
_TOPICS = {
    CAMERA_TOPIC: ("image", None),
    STEP_TOPIC: ("json", _STEP_SCHEMA),
    EPISODE_TOPIC: ("json", _EPISODE_SCHEMA),
    SEARCH_TOPIC: ("json", _SEARCH_SCHEMA),
    SEARCH_IMAGINED_TOPIC: ("image", None),
    SEARCH_CHILDREN_TOPIC: ("image", None),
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


_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_KNOWN_OPCODES = frozenset(int(op) for op in Opcode)


class DamagedLogError(ValueError):
    """An evaluation MCAP file is damaged (not merely cut short by a killed run)."""


@dataclass
class LogCheck:
    """What :func:`check_log` found in an evaluation MCAP file.

    Attributes:
        path: the file.
        summaries: the ``/episode`` summaries of the finished episodes that could be read.
        closed: the file ends with a valid footer (its run finished and closed it); a
            killed run's file is not closed.
        damage: what is wrong with the file, ``None`` for a whole file or one whose only
            fault is the unfinished tail a killed run leaves.
    """

    path: Path
    summaries: list
    closed: bool
    damage: str | None = None

    @property
    def episodes(self) -> int:
        return len(self.summaries)

    def warning(self) -> str:
        """One line: the file is damaged, and how many episodes could be read."""
        return (
            f"{self.path} is damaged ({self.damage}): {self.episodes} finished episode(s) "
            "could be read, the run may have held more"
        )


@dataclass
class _Scan:
    channels: dict
    messages: list  # (channel id, message), in file order
    closed: bool
    damage: str | None


def _structure(f, size: int) -> tuple[int | None, bool, str | None]:
    """Walk the file's top-level records: (where a killed run's file ends: the offset of
    its cut last record, or the file's size when it ends between records; ``None`` when
    it does not end so; closed, damage). A killed run leaves a prefix of a file: only its
    last record may be cut."""
    offset = len(_MAGIC)
    while offset < size:
        f.seek(offset)
        head = f.read(_RECORD_HEAD.size)
        if len(head) < _RECORD_HEAD.size:
            return offset, False, None
        opcode, length = _RECORD_HEAD.unpack(head)
        if opcode not in _KNOWN_OPCODES:
            return None, False, f"unknown record (opcode {opcode:#04x}) at byte {offset}"
        end = offset + _RECORD_HEAD.size + length
        if end > size:
            return offset, False, None
        if opcode == Opcode.FOOTER:
            f.seek(end)
            after = f.read(len(_MAGIC) + 1)
            if after != _MAGIC:
                if _MAGIC.startswith(after):  # killed between the footer and the magic
                    return end, False, None
                return None, False, f"the footer at byte {offset} is not followed by the end magic"
            return None, True, _summary_crc_problem(f, offset)
        offset = end
    return size, False, None  # cut right after a record: killed after a flush


def _summary_crc_problem(f, footer: int) -> str | None:
    """The index (summary section) against the CRC the footer holds."""
    f.seek(footer + _RECORD_HEAD.size)
    summary_start, summary_offset_start, crc = struct.unpack("<QQI", f.read(20))
    if crc == 0:
        return None
    if summary_start > footer:
        return f"the footer points its index past itself (byte {summary_start})"
    start = summary_start or footer
    f.seek(start)
    data = f.read(footer - start)
    head = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start)
    if zlib.crc32(head, zlib.crc32(data)) != crc:
        return "the index at its end fails its CRC"
    return None


def _scan(path: Path) -> _Scan:
    """Every readable message of ``path`` and whether the file is damaged."""
    size = path.stat().st_size
    channels, messages = {}, []
    with open(path, "rb") as f:
        if f.read(len(_MAGIC)) != _MAGIC:
            return _Scan(channels, messages, False, "it does not start with the MCAP magic")
        tail, closed, damage = _structure(f, size)
        if tail is not None and size >= 2 * len(_MAGIC):
            f.seek(size - len(_MAGIC))
            if f.read() == _MAGIC:  # a killed run never wrote the end magic
                damage = f"the record at byte {tail} runs past the end of a closed file"
        f.seek(0)
        reader = NonSeekingReader(f, validate_crcs=True)
        try:
            for _, channel, message in reader.iter_messages(log_time_order=False):
                channels.setdefault(channel.id, channel)
                messages.append((channel.id, message))
        except Exception as err:  # noqa: BLE001 (zstd, struct, CRC, EOF...: all damage)
            stop = f.tell()
            cut = tail is not None and (  # the reader ran into a killed run's end
                stop > tail or (stop == tail == size and isinstance(err, EndOfFile))
            )
            if not cut:
                reason = str(err) or type(err).__name__
                damage = damage or f"{type(err).__name__}: {reason}"[:300]
    return _Scan(channels, messages, closed, damage)


def _complete(scan: _Scan) -> list:
    """``(topic, message)`` up to the last ``/episode`` summary."""
    topic = {cid: channel.topic for cid, channel in scan.channels.items()}
    last = max(
        (i for i, (cid, _) in enumerate(scan.messages) if topic[cid] == EPISODE_TOPIC),
        default=-1,
    )
    return [(topic[cid], message) for cid, message in scan.messages[: last + 1]]


def iter_complete_messages(path: str | os.PathLike):
    """``(topic, message)`` of every finished episode, even in a file whose run was killed.

    Messages after the last ``/episode`` summary belong to an unfinished episode and are
    dropped. A damaged file yields what precedes the damage (see :func:`check_log`).
    """
    yield from _complete(_scan(Path(path)))


def read_episodes(path: str | os.PathLike) -> list[dict]:
    """The summaries of all finished episodes in an evaluation MCAP file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no MCAP file at {path}")
    return [
        json.loads(m.data) for topic, m in iter_complete_messages(path) if topic == EPISODE_TOPIC
    ]


def recorded_episodes(folder: str | os.PathLike) -> int | None:
    """How many episodes the ``results.json`` of a run folder counts (``None``: none, or
    unreadable). A run writes it once its log is closed, so its log holds at least that
    many."""
    try:
        return int(json.loads((Path(folder) / "results.json").read_text())["overall"]["episodes"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def check_log(path: str | os.PathLike, expected_episodes: int | None = None) -> LogCheck:
    """Read an evaluation MCAP file whole and say whether it is damaged.

    A killed run's file (cut inside its last record, no footer) is not damaged: its
    finished episodes are all there. ``expected_episodes`` (the count of the run's
    ``results.json``, see :func:`recorded_episodes`) catches a finished file cut short,
    which otherwise reads like a killed one.

    Examples:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "run.mcap"
        >>> with EpisodeLogWriter(path) as log:
        ...     log.write_summary({"episode": "reach-v3/0", "task": "reach-v3"})
        >>> check = check_log(path)
        >>> check.episodes, check.closed, check.damage
        (1, True, None)
        >>> check_log(path, expected_episodes=3).damage
        'results.json beside it counts 3 episodes, the file holds 1: it was cut short'
        >>> data = bytearray(path.read_bytes())
        >>> data[len(data) // 2] ^= 0xFF  # one flipped byte
        >>> _ = path.write_bytes(bytes(data))
        >>> check_log(path).damage is not None
        True
    """
    return read_log(path, expected_episodes)[0]


def read_log(path: str | os.PathLike, expected_episodes: int | None = None) -> tuple:
    """:func:`check_log`'s answer and the ``(topic, message)`` of every finished episode
    (as :func:`iter_complete_messages`), from one reading of the file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no MCAP file at {path}")
    scan = _scan(path)
    messages = _complete(scan)
    summaries = [json.loads(m.data) for t, m in messages if t == EPISODE_TOPIC]
    damage = scan.damage
    if damage is None and expected_episodes is not None and len(summaries) < expected_episodes:
        damage = (
            f"results.json beside it counts {expected_episodes} episodes, the file holds "
            f"{len(summaries)}: it was cut short"
        )
    return LogCheck(path, summaries, scan.closed, damage), messages


def damaged_resume_message(check: LogCheck) -> str:
    """Why a damaged file is not resumed, and what to do."""
    return (
        f"{check.warning()}. Resuming it would quietly run again every episode after the "
        f"damage, so it is not resumed: move it away (mv {check.path} {check.path}.damaged) "
        "and run the same command to evaluate from the first episode again, or choose "
        f"another --out (vlar inspect {check.path} --allow-damaged shows what it holds)"
    )


class EpisodeLogWriter:
    """Writes evaluation episodes to an MCAP file, one flushed block per episode.

    Args:
        path: the ``.mcap`` file.
        resume: if the file exists, keep its finished episodes and append after them
            (the file is rewritten once, without the unfinished episode). Without
            ``resume`` an existing file is an error, so nothing is ever overwritten. A
            damaged file (see :func:`check_log`) is not resumed: :class:`DamagedLogError`.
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
        self._image_schema = register_protobuf_schema(self._writer, CompressedImage)
        self._channels = {}  # registered on first use, from _TOPICS
        for topic in (CAMERA_TOPIC, STEP_TOPIC, EPISODE_TOPIC):
            self._channel(topic)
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
                self._channels[topic] = self._writer.register_channel(
                    topic, "protobuf", self._image_schema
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
        """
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
                self._add_image(CAMERA_TOPIC, stamp, "camera", images[t].transpose(1, 2, 0))
            if t in by_step:
                self._write_search(summary, by_step[t], stamp)
        end = start + max(len(actions) - 1, 0) * STEP_NS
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
