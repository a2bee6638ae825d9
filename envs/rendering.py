"""Fast, upright offscreen rendering of a Meta-World scene.

A default Meta-World frame costs about 50 ms whatever its size: the shadow map and
multisampled offscreen buffer dominate. Turning both off (and mirror reflections) brings a
64 px frame to about 5 ms (``quality="fast"``, the default). ``quality="full"`` keeps
Meta-World's visual settings: its frames equal, pixel for pixel, those of LeRobot's
Meta-World env (``lerobot.envs.metaworld``: its ``corner2`` camera moved to the pose of
``corner4`` and turned upright, 480 px), at about 180 ms per 480 px frame. Four of
Meta-World's cameras are mounted upside down; their frames are rotated by 180 degrees so
every camera gives an upright image.

Examples:
    >>> import vlar_torchrl.envs  # sets MUJOCO_GL for headless rendering
    >>> from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    >>> sim = ALL_V3_ENVIRONMENTS["reach-v3"]()
    >>> renderer = SceneRenderer(sim.model, size=64, camera="corner4")
    >>> renderer.render(sim.data).shape  # channels first, uint8
    (3, 64, 64)
"""

from __future__ import annotations

import atexit
import weakref

from .headless import configure_headless_rendering

configure_headless_rendering()  # before mujoco is imported here

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["CAMERAS", "MAX_IMAGE_SIZE", "MIN_IMAGE_SIZE", "QUALITIES", "SceneRenderer"]

#: Camera name -> whether its raw frame is upside down.
CAMERAS: dict[str, bool] = {
    "corner4": True,  # LeRobot's Meta-World view (its "corner2" moved to this pose)
    "corner": True,
    "corner2": True,
    "corner3": True,
    "topview": False,
    "behindGripper": False,
    "gripperPOV": False,
}
MIN_IMAGE_SIZE = 16
MAX_IMAGE_SIZE = 480  # Meta-World's offscreen buffer is 640 x 480 (LeRobot's frames: 480)
#: render qualities: "fast" (no shadows, multisampling, reflections) or Meta-World's "full"
QUALITIES = ("fast", "full")

# GL contexts must be freed before the interpreter tears down the EGL bindings, or
# MuJoCo's finalizers print tracebacks at exit.
_LIVE: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _close_all() -> None:
    for renderer in list(_LIVE):
        try:
            renderer.close()
        except Exception:  # the EGL display may already be gone at interpreter exit
            pass


def check_camera(camera: str, size: int, quality: str = "fast") -> None:
    """Raise a ``ValueError`` naming the problem for an unknown camera or quality, or a
    bad size."""
    if camera not in CAMERAS:
        raise ValueError(f"unknown camera {camera!r}; choose one of {', '.join(CAMERAS)}")
    if quality not in QUALITIES:
        choices = ", ".join(QUALITIES)
        raise ValueError(f"unknown render quality {quality!r}; choose one of {choices}")
    if not isinstance(size, int) or not MIN_IMAGE_SIZE <= size <= MAX_IMAGE_SIZE:
        raise ValueError(
            f"image size {size!r} is out of range: use an integer from {MIN_IMAGE_SIZE} to "
            f"{MAX_IMAGE_SIZE} pixels"
        )


def make_fast(model: mujoco.MjModel) -> None:
    """Disable shadows, multisampling and reflections: visual only, physics is untouched."""
    model.vis.quality.offsamples = 0
    model.light_castshadow[:] = 0
    model.mat_reflectance[:] = 0


class SceneRenderer:
    """Renders ``[3, size, size]`` uint8 frames of one camera, upright.

    The GL context is created on the first call to :meth:`render`, so the renderer can be
    built in one process and used in another (as ``ParallelEnv`` workers do).

    Args:
        model: the MuJoCo model to render; its visual settings are made fast in place.
        size: frame height and width in pixels, from 16 to 480.
        camera: one of :data:`CAMERAS`.
        quality: ``"fast"`` makes the model's visual settings fast in place
            (:func:`make_fast`); ``"full"`` leaves Meta-World's (LeRobot's frames).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        size: int = 64,
        camera: str = "corner4",
        quality: str = "fast",
    ):
        check_camera(camera, size, quality)
        if quality == "fast":
            make_fast(model)
        self.model = model
        self.size = size
        self.camera = camera
        self._flip = CAMERAS[camera]
        self._renderer: mujoco.Renderer | None = None
        self._frame = np.empty((size, size, 3), dtype=np.uint8)

    def render(self, data: mujoco.MjData) -> np.ndarray:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.size, self.size)
            if not _LIVE:
                # MuJoCo registers its EGL teardown at the first GL context; exit handlers
                # run last-registered first, so ours must be registered after it
                atexit.unregister(_close_all)
                atexit.register(_close_all)
            _LIVE.add(self)
        self._renderer.update_scene(data, camera=self.camera)
        self._renderer.render(out=self._frame)
        frame = self._frame[::-1, ::-1] if self._flip else self._frame
        return np.ascontiguousarray(frame.transpose(2, 0, 1))

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
