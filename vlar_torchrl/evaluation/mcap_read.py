"""Reading evaluation MCAP files back, and telling a killed run's file from a damaged one.

A killed run leaves a file cut inside (or between) its last records, and nothing else
wrong; anything else is damage: a chunk or data-section CRC mismatch, a record that does
not parse, an unknown record, a file that ends with a footer (it was closed) but does not
read through to it, an index (summary) CRC mismatch, or fewer finished episodes than the
``results.json`` beside the file counts (a finished run cut short). :func:`check_log`
tells them apart; :func:`read_episodes` and :func:`iter_complete_messages` read what a
killed file holds. The writer is :class:`~vlar_torchrl.evaluation.mcap_log.EpisodeLogWriter`.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.reader import NonSeekingReader

from .mcap_topics import EPISODE_TOPIC

__all__ = [
    "DamagedLogError",
    "LogCheck",
    "check_log",
    "damaged_resume_message",
    "iter_complete_messages",
    "read_episodes",
    "read_log",
    "recorded_episodes",
]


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
        >>> from vlar_torchrl.evaluation.mcap_log import EpisodeLogWriter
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
