"""Let a saved LeRobot policy take frames of any size: LeRobot's own resize step in its
preprocessor.

LeRobot's evaluation (``lerobot-eval --env.type=metaworld``) renders 480 px frames, while
policies trained on a CPU see small ones (32 to 128 px). LeRobot's processors already
have the step that bridges the two, ``ImageCropResizeProcessorStep`` (registered as
``image_crop_resize_processor``); :func:`add_image_resize` puts it into a saved policy's
``policy_preprocessor.json``, before normalisation, so every loader of the folder
(``lerobot-eval``, ``make_pre_post_processors(pretrained_path=...)``,
:class:`~vlar_torchrl.policies.lerobot_policy.LeRobotPolicy`) resizes frames to the size
the policy was trained on. Nothing else in the folder changes.

Examples:
    >>> from lerobot.processor import ProcessorStepRegistry
    >>> ProcessorStepRegistry.get(RESIZE_STEP).__name__  # LeRobot's own step
    'ImageCropResizeProcessorStep'
    >>> add_image_resize("runs/act/pretrained_model", 64)  # doctest: +SKIP
    (64, 64)
"""

from __future__ import annotations

from pathlib import Path

from .lerobot_folder import PREPROCESSOR_NAME, resolve_pretrained_folder

__all__ = ["RESIZE_STEP", "add_image_resize", "image_resize_of"]

#: the registry name of LeRobot's resize step
RESIZE_STEP = "image_crop_resize_processor"


def _pipeline(folder: Path):
    from lerobot.processor import PolicyProcessorPipeline

    return PolicyProcessorPipeline.from_pretrained(folder, config_filename=PREPROCESSOR_NAME)


def image_resize_of(path: str | Path) -> tuple[int, int] | None:
    """The ``(height, width)`` a saved policy's preprocessor resizes frames to, if any."""
    from lerobot.processor import ImageCropResizeProcessorStep

    for step in _pipeline(resolve_pretrained_folder(path)).steps:
        if isinstance(step, ImageCropResizeProcessorStep) and step.resize_size is not None:
            return tuple(int(v) for v in step.resize_size)
    return None


def add_image_resize(path: str | Path, size: int | tuple[int, int]) -> tuple[int, int]:
    """Make the saved policy at ``path`` resize every image to ``size`` first.

    Args:
        path: a LeRobot policy folder (``pretrained_model/`` or a folder holding one).
        size: the side (or ``(height, width)``) the policy was trained on.

    Returns the resize size. A folder that already resizes to another size is refused;
    to the same size, it is left as is.
    """
    from lerobot.processor import ImageCropResizeProcessorStep, NormalizerProcessorStep

    folder = resolve_pretrained_folder(path)
    resize = (int(size), int(size)) if isinstance(size, int) else tuple(int(v) for v in size)
    if len(resize) != 2 or min(resize) < 1:
        raise ValueError(f"size must be a positive side or (height, width), got {size!r}")
    have = image_resize_of(folder)
    if have is not None:
        if have != resize:
            raise ValueError(
                f"{folder} already resizes frames to {have}, not {resize}; retrain at that "
                "size or start from the folder lerobot-train wrote"
            )
        return resize
    pipeline = _pipeline(folder)
    steps = list(pipeline.steps)
    at = next((i for i, s in enumerate(steps) if isinstance(s, NormalizerProcessorStep)), 0)
    steps.insert(at, ImageCropResizeProcessorStep(resize_size=resize))
    pipeline.steps = steps
    pipeline.save_pretrained(folder, config_filename=PREPROCESSOR_NAME)
    return resize
