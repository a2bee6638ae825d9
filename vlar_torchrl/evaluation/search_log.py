"""The reasoner's searches of an episode as plain records, and pictures of them.

:func:`search_records` turns the trajectory of one reasoner episode (what
:func:`~vlar_torchrl.evaluation.run_episodes` returns for a
:class:`~vlar_torchrl.reasoner.VLAReasoner`) into one record per step where a search ran:
the base policy's proposal, the search's choice, the executed action (eq. 1), the root
children of the tree (action, Q, counts, value, prior) and, when the world model imagines
camera frames, the frame of the chosen child and of every child (see
``MCTSConfig.record_images``). :class:`~vlar_torchrl.evaluation.EpisodeLogWriter` writes
them to MCAP (``write_episode(..., search=records)``) and ``vlar inspect`` reads them back.

:func:`render_tile` draws a frame with text under it (the pictures of the MCAP topics
``/search/imagined`` and ``/search/children`` and of ``vlar inspect --strip``), and
:func:`crop_frame` gets the exact frame back out of such a picture.

Examples:
    >>> import numpy as np, torch
    >>> from vlar_torchrl.envs import MetaWorldConfig, make_batched_env, make_env
    >>> from vlar_torchrl.evaluation import run_episodes
    >>> from vlar_torchrl.policies import ScriptedExpert
    >>> from vlar_torchrl.prior import KDEPrior
    >>> from vlar_torchrl.reasoner import ReasonerConfig, VLAReasoner
    >>> from vlar_torchrl.search import MCTSConfig
    >>> from vlar_torchrl.values import OracleRewardValue
    >>> from vlar_torchrl.world_models import SimulatorWorldModel
    >>> env = make_batched_env("reach", 1, MetaWorldConfig(render=False, return_sim_state=True))
    >>> world_model = SimulatorWorldModel(make_env("reach", render=False, return_sim_state=True))
    >>> search = MCTSConfig(num_samples=16, num_children=3, max_depth=1)
    >>> reasoner = VLAReasoner(ScriptedExpert("reach"), KDEPrior(torch.rand(300, 4) * 2 - 1),
    ...     world_model, OracleRewardValue(), ReasonerConfig(search_every=2, search=search))
    >>> (episode,) = run_episodes(env, reasoner, [0], max_steps=4)
    >>> records = search_records(episode)
    >>> [r["step"] for r in records], len(records[0]["children"])
    ([0, 2], 3)
    >>> sorted(records[0]["children"][0])
    ['action', 'count', 'index', 'log_prior', 'q', 'value', 'visits']
    >>> tile = render_tile(np.zeros((3, 8, 8), np.uint8), ["Q 0.5"], width=32)
    >>> tile.shape, crop_frame(tile, (3, 8, 8), width=32).shape
    ((58, 40, 3), (3, 8, 8))
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch
from tensordict import TensorDictBase

from vlar_torchrl.search.contract import CHILD_FIELDS, ROOT_FIELDS, StatField

__all__ = [
    "IMAGINED_WIDTH",
    "CHILD_WIDTH",
    "LINE_PX",
    "TILE_PAD",
    "children_view",
    "crop_frame",
    "display_width",
    "imagined_view",
    "label_height",
    "render_tile",
    "search_records",
]

#: smallest width, in pixels, the imagined frame of ``/search/imagined`` is shown at
#: (it is enlarged by a whole factor, so every pixel of the frame stays exact)
IMAGINED_WIDTH = 256
#: the same for each child's frame in ``/search/children``
CHILD_WIDTH = 128
#: height of one line of text under a tile
LINE_PX = 14
#: border around a frame (coloured for the chosen child)
TILE_PAD = 4

_BORDER = (40, 40, 40)
_HIGHLIGHT = (255, 160, 0)
_NO_IMAGE = (128, 128, 128)

_SEARCHED = ("reasoner", "searched")
_PROPOSAL = ("reasoner", "proposal")
_STATS = ("reasoner", "search")
# the children's numbers of a record (their action is flattened apart), from SearchStats
_CHILD_NUMBERS = tuple(f for f in CHILD_FIELDS if f.name != "child_action")


def search_records(trajectory: TensorDictBase) -> list[dict]:
    """One record per step of the episode ``trajectory`` ``[T]`` where a search ran.

    Each record holds ``step`` (index in the episode), ``decision``, ``vla_action`` (the
    base policy's proposal, flattened: a whole chunk in chunk mode), ``search_action``
    (the action of the chosen root child, or the proposal on fallback),
    ``executed_action`` (``"action"``, eq. 1), ``children`` (one dict per root child:
    ``index``, ``action``, ``q``, ``count``, ``visits``, ``value``, ``log_prior``; empty
    when the root was never expanded), ``chosen`` (-1 on fallback), ``fallback``,
    ``expansions``, ``time_s``, ``model_time_s``, ``value_time_s`` as Python numbers and
    lists (the record names of :class:`~vlar_torchrl.search.SearchStats`' fields,
    :data:`~vlar_torchrl.search.contract.CHILD_FIELDS` and ``ROOT_FIELDS``), and, when
    the planner recorded frames, ``imagined`` uint8 ``[C, H, W]`` (the chosen child's
    frame, absent on fallback) and ``children_images`` uint8 ``[k, C, H, W]``.

    A trajectory without the reasoner's keys (another policy) gives ``[]``.
    """
    keys = set(trajectory.keys(True, True))
    if _SEARCHED not in keys or _PROPOSAL not in keys or (*_STATS, "chosen") not in keys:
        return []
    if trajectory.batch_dims != 1:
        raise ValueError(
            f"search_records takes the trajectory of one episode, batch size [T], got "
            f"{tuple(trajectory.batch_size)}; pass the episodes of run_episodes one by one"
        )
    T = trajectory.batch_size[0]
    searched = trajectory.get(_SEARCHED).reshape(T).cpu()
    steps = searched.nonzero().squeeze(1).tolist()
    if not steps:
        return []
    stats = trajectory.get(_STATS)[searched].cpu()
    col = {key: stats.get(key).numpy() for key in stats.keys() if key != "child_action"}
    child_action = stats.get("child_action").reshape(len(steps), -1, _action_dim(stats)).numpy()
    proposal = trajectory.get(_PROPOSAL)[searched].reshape(len(steps), -1).cpu().numpy()
    executed = trajectory.get("action")[searched].reshape(len(steps), -1).cpu().numpy()
    decision = (
        trajectory.get(("reasoner", "decision"))[searched].reshape(-1).tolist()
        if ("reasoner", "decision") in keys
        else [None] * len(steps)
    )
    records = []
    for i, step in enumerate(steps):
        chosen = int(col["chosen"][i])
        expanded = int(col["expansions"][i]) > 0
        children = []
        if expanded:
            children = [
                {
                    "index": j,
                    "action": _floats(child_action[i, j]),
                    **{
                        f.record: float(col[f.name][i, j])
                        for f in _CHILD_NUMBERS
                        if f.name in col  # an optional field the planner did not write
                    },
                }
                for j in range(child_action.shape[1])
            ]
        record = {
            "step": int(step),
            "decision": None if decision[i] is None else int(decision[i]),
            "vla_action": _floats(proposal[i]),
            "search_action": _floats(child_action[i, chosen] if chosen >= 0 else proposal[i]),
            "executed_action": _floats(executed[i]),
            "children": children,
            **{f.record: _python(f, col[f.name][i]) for f in ROOT_FIELDS},
        }
        if "chosen_image" in col and chosen >= 0:
            record["imagined"] = np.ascontiguousarray(col["chosen_image"][i], dtype=np.uint8)
        if "child_image" in col and children:
            record["children_images"] = np.ascontiguousarray(col["child_image"][i], np.uint8)
        records.append(record)
    return records


def _python(field: StatField, value):
    """A root statistic as the Python number its dtype says (bool, int or float)."""
    if field.dtype == torch.bool:
        return bool(value)
    if field.dtype.is_floating_point:
        return float(value)
    return int(value)


def _action_dim(stats: TensorDictBase) -> int:
    shape = stats.get("child_action").shape  # [n, k, *action_shape]
    return math.prod(shape[2:])


def _floats(values) -> list[float]:
    return [float(x) for x in np.asarray(values).reshape(-1)]


# ---------------------------------------------------------------------- pictures
@lru_cache(maxsize=None)
def _font(size: int = LINE_PX - 2):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # Pillow < 10.1 or no FreeType: the bitmap font
        return ImageFont.load_default()


def label_height(lines: int) -> int:
    """Height in pixels of the text band under a tile of ``lines`` lines."""
    return LINE_PX * lines + 4


def display_width(width: int, at_least: int) -> int:
    """The width a frame ``width`` px wide is shown at: enlarged by the smallest whole
    factor that makes it ``at_least`` px wide (never shrunk)."""
    return width * max(1, math.ceil(at_least / width))


def render_tile(
    frame: np.ndarray | None,
    lines: list[str],
    *,
    width: int,
    height: int | None = None,
    highlight: bool = False,
) -> np.ndarray:
    """A frame shown ``width`` px wide, with ``lines`` of text under it, as ``[h, w, 3]``.

    Args:
        frame: uint8 ``[C, H, W]`` (C = 1 or 3), or ``None`` for a grey "no image" tile.
        lines: text under the frame, one string per line.
        width: displayed width of the frame (nearest-neighbour resize: a whole multiple of
            the frame's width keeps every pixel exact, see :func:`crop_frame`).
        height: displayed height for a ``None`` frame (default: ``width``).
        highlight: draw the border in orange (the chosen child).

    The frame lies at ``(TILE_PAD, TILE_PAD)``; the tile is ``TILE_PAD`` wider on each
    side and has ``label_height(len(lines))`` more rows under the frame.
    """
    from PIL import Image, ImageDraw

    if frame is None:
        shown_h = width if height is None else height
        picture = Image.new("RGB", (width, shown_h), _NO_IMAGE)
        ImageDraw.Draw(picture).text((4, 4), "no image", fill=(255, 255, 255), font=_font())
    else:
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[0] not in (1, 3) or frame.dtype != np.uint8:
            raise ValueError(
                f"a frame must be uint8 [C, H, W] with C = 1 or 3, got {frame.dtype} "
                f"{tuple(frame.shape)}"
            )
        if frame.shape[0] == 1:
            frame = np.repeat(frame, 3, axis=0)
        _, h, w = frame.shape
        shown_h = round(h * width / w)
        picture = Image.fromarray(np.ascontiguousarray(frame.transpose(1, 2, 0)))
        picture = picture.resize((width, shown_h), Image.NEAREST)
    band = label_height(len(lines))
    tile = Image.new(
        "RGB",
        (width + 2 * TILE_PAD, shown_h + 2 * TILE_PAD + band),
        _HIGHLIGHT if highlight else _BORDER,
    )
    tile.paste(picture, (TILE_PAD, TILE_PAD))
    draw = ImageDraw.Draw(tile)
    top = TILE_PAD + shown_h + TILE_PAD
    draw.rectangle([TILE_PAD, top, TILE_PAD + width - 1, top + band - 1], fill=(0, 0, 0))
    for i, line in enumerate(lines):
        draw.text((TILE_PAD + 3, top + 2 + i * LINE_PX), line, fill=(255, 255, 255), font=_font())
    return np.asarray(tile)


def crop_frame(tile: np.ndarray, frame_shape: tuple, *, width: int) -> np.ndarray:
    """The uint8 ``[C, H, W]`` frame of a tile drawn by :func:`render_tile` with ``width``
    a whole multiple of the frame's width (``frame_shape`` is ``[C, H, W]``)."""
    c, h, w = (int(x) for x in frame_shape)
    if width % w:
        raise ValueError(f"width={width} is not a whole multiple of the frame's width {w}")
    s = width // w
    region = np.asarray(tile)[TILE_PAD : TILE_PAD + h * s : s, TILE_PAD : TILE_PAD + w * s : s]
    if region.shape[:2] != (h, w):
        raise ValueError(
            f"the picture ({tuple(np.asarray(tile).shape)}) is too small to hold a "
            f"{h}x{w} frame shown {width} px wide"
        )
    frame = np.ascontiguousarray(region.transpose(2, 0, 1))
    return frame[:1] if c == 1 else frame


def _qv(children: list[dict], index: int) -> str:
    if not 0 <= index < len(children):
        return "no choice (fallback)"
    child = children[index]
    return f"Q {child['q']:.3f}  V {child['value']:.3f}"


def imagined_view(record: dict) -> np.ndarray:
    """``/search/imagined``: the chosen child's imagined frame with its Q and value."""
    frame = record["imagined"]
    chosen, children = record["chosen"], record["children"]
    lines = [f"step {record['step']}  child {chosen} of {len(children)}", _qv(children, chosen)]
    return render_tile(frame, lines, width=display_width(frame.shape[-1], IMAGINED_WIDTH))


def children_view(record: dict) -> np.ndarray:
    """``/search/children``: every root child's frame side by side, each with its index,
    Q and value; the chosen one has an orange border and a ``*``."""
    frames = record["children_images"]
    width = display_width(frames.shape[-1], CHILD_WIDTH)
    tiles = []
    for j, child in enumerate(record["children"]):
        mark = " *" if j == record["chosen"] else ""
        lines = [f"#{j}{mark}", f"Q {child['q']:.3f}", f"V {child['value']:.3f}"]
        tiles.append(render_tile(frames[j], lines, width=width, highlight=bool(mark)))
    return np.concatenate(tiles, axis=1)
