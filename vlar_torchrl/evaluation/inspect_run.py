"""``vlar inspect RUN.mcap``: what the reasoner's searches did in an evaluation run.

:func:`inspect_mcap` reads an evaluation MCAP file (:mod:`~vlar_torchrl.evaluation.mcap_log`)
and summarises its episodes (success per task) and its searches (``/search``): how many,
how long they took and which share of that went to the world model and to the value,
how often they fell back to the proposal or kept the proposal child (index 0 when
``MCTSConfig.include_proposal``), how far apart the Q values of the root children were,
and how far the executed action moved from the VLA's. :func:`format_inspect` prints it.

A damaged file (see :func:`~vlar_torchrl.evaluation.mcap_log.check_log`: a CRC mismatch, a
record that does not parse, a finished run's file cut short...) is summarised up to the
damage, and the summary says so (``damage``; a ``warning:`` line naming the file and how
many episodes could be read); ``vlar inspect`` then exits with status 3 unless
``--allow-damaged``. A killed run's file, cut inside its unfinished last episode, is no
damage.

:func:`export_strip` draws one episode as a PNG strip, the paper's Fig. 4: in the first
row the real camera frames at every ``every``-th searched step, in the second the frame
the world model imagined for the chosen child (grey "no image" where it imagines none),
each tile with its step, the chosen child's Q and value.

Examples:
    >>> import tempfile, pathlib
    >>> import numpy as np
    >>> from vlar_torchrl.evaluation import EpisodeLogWriter
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "eval.mcap"
    >>> child = dict(action=[0.0], count=1.0, visits=0.0, log_prior=0.0)
    >>> record = dict(step=0, decision=1, vla_action=[0.0], search_action=[0.5],
    ...     executed_action=[0.2], chosen=1, fallback=False, expansions=1, time_s=0.01,
    ...     model_time_s=0.008, value_time_s=0.001, imagined=np.zeros((3, 8, 8), np.uint8),
    ...     children=[dict(child, index=0, q=0.1, value=0.1),
    ...               dict(child, index=1, q=0.4, value=0.4, action=[0.5])])
    >>> with EpisodeLogWriter(path) as log:
    ...     log.write_episode({"episode": "reach-v3/0", "task": "reach-v3", "success": True},
    ...         np.zeros((2, 39)), np.zeros((2, 1)), np.zeros(2), np.ones(2, bool),
    ...         images=np.zeros((2, 3, 8, 8), np.uint8), search=[record])
    >>> summary = inspect_mcap(path)
    >>> search = summary["search"]
    >>> summary["episodes"], search["searches"], round(search["mean_q_spread"], 3)
    (1, 1, 0.3)
    >>> print(format_inspect(summary).splitlines()[1])
    episodes: 1, successes: 1 (100.0%)
    >>> export_strip(path, "reach-v3/0", path.parent / "strip.png").name
    'strip.png'
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

from .mcap_log import (
    CAMERA_TOPIC,
    EPISODE_TOPIC,
    SEARCH_IMAGINED_TOPIC,
    SEARCH_TOPIC,
    STEP_TOPIC,
    iter_complete_messages,
    read_log,
    recorded_episodes,
)
from .search_log import IMAGINED_WIDTH, crop_frame, display_width, render_tile
from .summary import error_causes, format_error_causes

__all__ = [
    "STRIP_WIDTH",
    "InspectConfig",
    "export_strip",
    "format_inspect",
    "inspect_mcap",
    "run_inspect",
    "search_statistics",
]

#: displayed width of each frame of a strip
STRIP_WIDTH = 128
_MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class InspectConfig:
    """``vlar inspect``: summarise an evaluation run, optionally draw one episode.

    Attributes:
        path: an evaluation MCAP file, or a run folder holding ``eval.mcap``.
        episode: an episode id (``reach-v3/0``): search statistics of this episode only,
            and the episode of the strip (default: every episode; the strip draws the
            first one that searched).
        strip: write a PNG strip of the episode (real frames over imagined ones) here.
        every: draw every n-th searched step.
        max_frames: most steps in the strip.
        allow_damaged: exit with status 0 for a damaged file too. Without it a damaged
            file (its summary covers only the episodes before the damage, and says so
            in a ``warning:`` line) makes ``vlar inspect`` exit with status 3.
    """

    path: tyro.conf.Positional[Path]
    episode: str | None = None
    strip: Path | None = None
    every: int = 10
    max_frames: int = 12
    allow_damaged: bool = False

    def validate(self) -> None:
        if self.every < 1:
            raise ValueError(f"every must be >= 1, got {self.every}")
        if self.max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {self.max_frames}")


# ---------------------------------------------------------------------- reading
def _mcap_path(path: str | os.PathLike) -> Path:
    path = Path(path)
    if path.is_dir():
        inner = path / "eval.mcap"
        if not inner.exists():
            raise FileNotFoundError(
                f"{path} is a folder without eval.mcap; pass an evaluation run folder "
                "(vlar eval --out FOLDER) or the .mcap file itself"
            )
        path = inner
    if not path.exists():
        raise FileNotFoundError(f"no MCAP file at {path}")
    with open(path, "rb") as f:
        if f.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
            raise ValueError(
                f"{path} is not an MCAP file (it does not start with the MCAP magic); pass "
                "the eval.mcap of a run"
            )
    return path


def _read(
    path: Path,
    *,
    images_of: str | None = None,
    times: set | None = None,
    messages: list | None = None,
) -> dict:
    """Summaries and ``/search`` records by episode; for the episode ``images_of`` also the
    stamps of its steps and its camera PNGs, and the ``/search/imagined`` PNGs at
    ``times``, by stamp (the writer puts a step's ``/step`` before its frames).
    ``messages``: the file's complete messages, already read."""
    summaries, searches, stamps = [], {}, {}
    camera, imagined = {}, {}
    steps_seen = set()
    for topic, message in iter_complete_messages(path) if messages is None else messages:
        if topic == EPISODE_TOPIC:
            summaries.append(json.loads(message.data))
        elif topic == SEARCH_TOPIC:
            record = json.loads(message.data)
            record["log_time"] = message.log_time
            searches.setdefault(record["episode"], []).append(record)
        elif images_of is None:
            continue
        elif topic == STEP_TOPIC:
            step = json.loads(message.data)
            if step["episode"] == images_of:
                stamps[step["step"]] = message.log_time
                steps_seen.add(message.log_time)
        elif topic == CAMERA_TOPIC and message.log_time in steps_seen:
            camera[message.log_time] = message.data
        elif topic == SEARCH_IMAGINED_TOPIC and message.log_time in (times or ()):
            imagined[message.log_time] = message.data
    return {
        "summaries": summaries,
        "searches": searches,
        "stamps": stamps,
        "camera": camera,
        "imagined": imagined,
    }


def _unknown_episode(episode: str, summaries: list[dict]) -> ValueError:
    ids = [s["episode"] for s in summaries]
    shown = ", ".join(ids[:5]) + (f" ... ({len(ids)} in all)" if len(ids) > 5 else "")
    return ValueError(f"unknown episode {episode!r}; the run has {shown or 'no finished episodes'}")


# ---------------------------------------------------------------------- statistics
def search_statistics(records: list[dict]) -> dict | None:
    """Statistics of search records (``/search`` messages or
    :func:`~vlar_torchrl.evaluation.search_log.search_records`), ``None`` for none.

    ``time_s`` is the mean, median and 95th percentile of the decision's time;
    ``model_time_share`` and ``value_time_share`` the parts of the total search time spent
    in the world model and in the value; ``fallback_rate`` the share of searches that
    returned the proposal; ``proposal_chosen_rate`` the share of the other searches that
    chose root child 0 (the proposal itself when ``include_proposal``);
    ``mean_q_spread`` the mean over searches of max Q - min Q among the root children the
    search evaluated (count > 0); ``mean_action_change`` the mean L2 distance between the
    executed action and the VLA's (its first action in chunk mode).
    """
    if not records:
        return None
    times = np.array([r["time_s"] for r in records], dtype=float)
    total = float(times.sum())
    model = sum(r["model_time_s"] for r in records)
    value = sum(r["value_time_s"] for r in records)
    choices = [r["chosen"] for r in records if r["chosen"] >= 0]
    spreads = []
    for r in records:
        q = [c["q"] for c in r["children"] if (c["count"] or 0) > 0 and c["q"] is not None]
        q = [x for x in q if np.isfinite(x)]
        if q:
            spreads.append(max(q) - min(q))
    changes = []
    for r in records:
        executed = np.asarray(r["executed_action"], dtype=float)
        vla = np.asarray(r["vla_action"], dtype=float)[: executed.size]
        changes.append(float(np.linalg.norm(executed - vla)))
    return {
        "searches": len(records),
        "episodes": len({r.get("episode") for r in records}),
        "time_s": {
            "mean": float(times.mean()),
            "median": float(np.median(times)),
            "p95": float(np.percentile(times, 95)),
        },
        "model_time_share": model / total if total > 0 else float("nan"),
        "value_time_share": value / total if total > 0 else float("nan"),
        "fallback_rate": sum(bool(r["fallback"]) for r in records) / len(records),
        "proposal_chosen_rate": (
            sum(c == 0 for c in choices) / len(choices) if choices else float("nan")
        ),
        "mean_expansions": float(np.mean([r["expansions"] for r in records])),
        "mean_q_spread": float(np.mean(spreads)) if spreads else float("nan"),
        "mean_action_change": float(np.mean(changes)),
        "with_images": sum(r.get("image_shape") is not None for r in records),
    }


def inspect_mcap(path: str | os.PathLike, episode: str | None = None) -> dict:
    """Summary of the evaluation run in ``path`` (an ``.mcap`` file or a run folder).

    Returns ``path``, ``episodes``, ``successes``, ``success_rate``, ``tasks`` (per task:
    ``episodes``, ``successes``, ``success_rate``), ``policies``, ``episode``,
    ``search``: :func:`search_statistics` of every searched step (of ``episode`` alone
    when given), ``None`` for a run whose policy never searched, ``closed`` (the file
    ends with its footer: the run finished), ``damage`` (``None``, or what is wrong with
    the file: then the rest covers only the episodes before the damage) and ``warning``
    (the line saying so, or ``None``).
    """
    path = _mcap_path(path)
    beside = path.parent  # a run folder's results.json counts what its log must hold
    is_run = path.name == "eval.mcap" and (beside / "config.json").exists()
    check, messages = read_log(path, recorded_episodes(beside) if is_run else None)
    data = _read(path, messages=messages)
    summaries = data["summaries"]
    if episode is not None and episode not in {s["episode"] for s in summaries}:
        raise _unknown_episode(episode, summaries)
    tasks: dict[str, dict] = {}
    for s in summaries:
        block = tasks.setdefault(s["task"], {"episodes": 0, "successes": 0})
        block["episodes"] += 1
        block["successes"] += bool(s.get("success"))
    for block in tasks.values():
        block["success_rate"] = block["successes"] / block["episodes"]
    successes = sum(bool(s.get("success")) for s in summaries)
    if episode is None:
        records = [r for rs in data["searches"].values() for r in rs]
    else:
        records = data["searches"].get(episode, [])
    return {
        "path": str(path),
        "episodes": len(summaries),
        "successes": successes,
        "success_rate": successes / len(summaries) if summaries else float("nan"),
        "tasks": tasks,
        "policies": sorted({str(s.get("policy", "?")) for s in summaries}),
        "episode": episode,
        "error_causes": error_causes(
            [s for s in summaries if episode is None or s["episode"] == episode]
        ),
        "search": search_statistics(records),
        "closed": check.closed,
        "damage": check.damage,
        "warning": None if check.damage is None else check.warning(),
    }


def _percent(x: float) -> str:
    return "n/a" if not np.isfinite(x) else f"{100 * x:.1f}%"


def format_inspect(summary: dict) -> str:
    """:func:`inspect_mcap`'s summary as readable text."""
    lines = [f"run: {summary['path']}"]
    if summary.get("warning"):
        lines.append(f"warning: {summary['warning']}")
    lines.append(
        f"episodes: {summary['episodes']}, successes: {summary['successes']} "
        f"({_percent(summary['success_rate'])})"
    )
    for task, block in summary["tasks"].items():
        lines.append(
            f"  {task}: {block['successes']}/{block['episodes']} "
            f"({_percent(block['success_rate'])})"
        )
    causes = summary.get("error_causes") or []
    lines += format_error_causes(causes)
    search = summary["search"]
    scope = f"episode {summary['episode']}" if summary.get("episode") else "all episodes"
    if search is None:
        policies = ", ".join(summary.get("policies", [])) or "unknown"
        failed = sum(c["episodes"] for c in causes)
        if causes and failed >= (1 if summary.get("episode") else summary["episodes"]):
            why = "every episode failed to run (errors above)"
        elif "reasoner" in summary.get("policies", []):
            why = "the reasoner ran no search (search_every, or episodes that failed to run)"
        else:
            why = "this was not a reasoner run"
        lines.append(f"no search records in {scope}: {why} (policy: {policies})")
        return "\n".join(lines)
    t = search["time_s"]
    lines += [
        f"searches ({scope}): {search['searches']} in {search['episodes']} episode(s), "
        f"{search['mean_expansions']:.2f} expansions each, "
        f"{search['with_images']} with imagined frames",
        f"  time per search: mean {1e3 * t['mean']:.1f} ms, median {1e3 * t['median']:.1f} ms,"
        f" p95 {1e3 * t['p95']:.1f} ms",
        f"  time in the world model {_percent(search['model_time_share'])}, in the value "
        f"{_percent(search['value_time_share'])}",
        f"  fallback to the proposal: {_percent(search['fallback_rate'])}; proposal child "
        f"(index 0) chosen: {_percent(search['proposal_chosen_rate'])}",
        f"  mean Q spread (max - min) among evaluated root children: {search['mean_q_spread']:.4g}",
        f"  mean |executed - VLA action| (L2): {search['mean_action_change']:.4g}",
    ]
    return "\n".join(lines)


# ---------------------------------------------------------------------- strip
def _decode_png(data: bytes) -> np.ndarray:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from PIL import Image

    image = CompressedImage.FromString(data)
    return np.asarray(Image.open(io.BytesIO(image.data)).convert("RGB"))


def export_strip(
    path: str | os.PathLike,
    episode: str | None,
    out_png: str | os.PathLike,
    every: int = 10,
    max_frames: int = 12,
) -> Path:
    """Write the PNG strip of ``episode`` (``None``: the first one that searched).

    Takes every ``every``-th searched step, at most ``max_frames``: row 1 the real camera
    frames there, row 2 the chosen child's imagined frame (grey "no image" tiles where
    the world model imagined none, or the run logged no camera), each tile
    :data:`STRIP_WIDTH` px wide with its step, the chosen child's Q and value. Returns
    the written path.
    """
    InspectConfig(Path(path), episode, Path(out_png), every, max_frames).validate()
    path = _mcap_path(path)
    data = _read(path)
    summaries, searches = data["summaries"], data["searches"]
    if episode is not None and episode not in {s["episode"] for s in summaries}:
        raise _unknown_episode(episode, summaries)
    if episode is None:
        episode = next((s["episode"] for s in summaries if s["episode"] in searches), None)
        if episode is None:
            policies = ", ".join(sorted({str(s.get("policy", "?")) for s in summaries}))
            raise ValueError(
                f"{path} has no search records (/search): it was not a reasoner run "
                f"(policy: {policies or 'unknown'}), so there are no imagined futures to draw"
            )
    records = sorted(searches.get(episode, []), key=lambda r: r["step"])
    if not records:
        policy = next((s.get("policy") for s in summaries if s["episode"] == episode), "?")
        raise ValueError(
            f"episode {episode} of {path} has no search records (/search): it was not a "
            f"reasoner run (policy: {policy}), so there are no imagined futures to draw"
        )
    picked = records[::every][:max_frames]
    data = _read(path, images_of=episode, times={r["log_time"] for r in picked})
    rows = ([], [])
    for r in picked:
        chosen = r["chosen"]
        if r["fallback"] or chosen < 0 or r.get("chosen_q") is None:
            qv = "fallback: no choice"
        else:
            qv = f"Q {r['chosen_q']:.3f}  V {r['chosen_value']:.3f}"
        real = data["camera"].get(data["stamps"].get(r["step"], r["log_time"]))
        real = None if real is None else _decode_png(real).transpose(2, 0, 1)
        imagined = data["imagined"].get(r["log_time"])
        shape = r.get("image_shape")
        if imagined is not None and shape:
            width = display_width(shape[-1], IMAGINED_WIDTH)
            imagined = crop_frame(_decode_png(imagined), shape, width=width)
        else:
            imagined = None
        rows[0].append((real, [f"real  step {r['step']}", qv]))
        rows[1].append((imagined, [f"imagined  child {chosen}", qv]))
    shown = [
        round(f.shape[1] * STRIP_WIDTH / f.shape[2])
        for row in rows
        for f, _ in row
        if f is not None
    ]
    height = shown[0] if shown else STRIP_WIDTH  # of the grey tiles
    strip = np.concatenate(
        [
            np.concatenate(
                [render_tile(f, text, width=STRIP_WIDTH, height=height) for f, text in row],
                axis=1,
            )
            for row in rows
        ],
        axis=0,
    )
    from PIL import Image

    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(strip).save(out_png)
    return out_png


def run_inspect(cfg: InspectConfig) -> dict:
    """``vlar inspect``: :func:`inspect_mcap`, and the strip when ``cfg.strip`` is set
    (its path under ``"strip"`` in the returned summary)."""
    cfg.validate()
    summary = inspect_mcap(cfg.path, cfg.episode)
    summary["strip"] = None
    if cfg.strip is not None:
        summary["strip"] = str(
            export_strip(cfg.path, cfg.episode, cfg.strip, cfg.every, cfg.max_frames)
        )
    return summary
