"""Train a LeRobot policy (ACT or Diffusion) on our demonstrations with LeRobot's trainer.

``train_lerobot`` runs LeRobot's own ``lerobot_train`` script, offline (no hub, no
wandb, no backbone download), seeded, on one local LeRobot dataset folder, writing into
``<out>.partial/lerobot/``: LeRobot's progress bar and log lines (every ``log_every``
steps) pass through to the terminal and into ``<out>.partial/train.log``, and it saves
a checkpoint every ``checkpoint_every`` steps. A killed run is resumed by the same
command, through LeRobot's ``--resume`` from its last checkpoint. When it finishes, the
last ``pretrained_model/`` (config, weights, processors, LeRobot's train config) is kept
under ``out/pretrained_model/`` beside ``train_lerobot_config.json`` (this config) and
``metrics.json``; LeRobot's checkpoints (with optimiser states) are dropped. Load it
with :meth:`vlar_torchrl.policies.lerobot_policy.LeRobotPolicy.from_pretrained`.

LeRobot's trainer has no held-out split: evaluate the result with ``vlar eval --policy
lerobot`` on unseen layouts.

Examples:
    >>> from vlar_torchrl.trainers.lerobot_policy import TrainLeRobotConfig, lerobot_train_args
    >>> cfg = TrainLeRobotConfig(policy="act", steps=100, width=64)
    >>> args = lerobot_train_args(cfg, "runs/act.partial/lerobot")
    >>> "--policy.pretrained_backbone_weights=null" in args, "--policy.dim_model=64" in args
    (True, True)
    >>> "--wandb.enable=false" in args, "--policy.push_to_hub=false" in args
    (True, True)
"""

from __future__ import annotations

import codecs
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from vlar_torchrl.data import check_dataset_files
from vlar_torchrl.policies.lerobot_resize import add_image_resize

from .run_dir import RunDir, config_json

__all__ = ["TrainLeRobotConfig", "lerobot_train_args", "resume_args", "train_lerobot"]

RUN_CONFIG = "train_lerobot_config.json"
METRICS = "metrics.json"
LOG = "train.log"
LEROBOT_DIR = "lerobot"
#: Diffusion's forward-diffusion schedule length in LeRobot (``num_train_timesteps``)
_DIFFUSION_TRAIN_TIMESTEPS = 100


@dataclass
class TrainLeRobotConfig:
    """A LeRobot policy training run.

    Attributes:
        policy: LeRobot's policy type, ``act`` or ``diffusion``.
        data: one LeRobot dataset folder (as written by ``vlar collect``).
        out: the folder of the trained policy (must not exist, unless resuming).
        steps: optimiser steps.
        batch_size: samples per step.
        lr: learning rate (ACT: also its backbone's); ``None``: LeRobot's preset (ACT
            1e-5, Diffusion 1e-4).
        seed: seeds LeRobot's initialisation and batches.
        checkpoint_every: steps between LeRobot checkpoints (what a resume restarts from).
        log_every: steps between LeRobot's log lines (loss, gradient norm, speed).
        num_workers: data-loading worker processes (0: in the training process).
        device: ``cpu`` or ``cuda``.
        chunk_size: actions predicted per call: ACT's ``chunk_size``, Diffusion's
            ``horizon`` (a multiple of ``2 ** layers``).
        n_action_steps: actions of each chunk executed before predicting again.
        n_obs_steps: Diffusion's observation history (ACT takes 1 frame).
        width: ACT's transformer width ``dim_model`` (feed-forward 4x, one head per 64);
            Diffusion's first U-Net width (``down_dims`` doubles per level). ``None``: 256
            for ACT, 64 for Diffusion (both train 3000 steps on the 50-demonstration
            mw-dev set in about 14 minutes on 2 busy cores).
        layers: ACT's encoder layers (and VAE encoder layers); Diffusion's U-Net levels.
        noise_scheduler: Diffusion's sampler, ``DDIM`` (few deterministic steps) or ``DDPM``.
        num_inference_steps: Diffusion's denoising steps per chunk (DDIM).
        resize_images: put LeRobot's resize step in the saved preprocessor
            (:func:`vlar_torchrl.policies.lerobot_resize.add_image_resize`): the policy
            then takes frames of any size, resized to the dataset's, as LeRobot's own
            evaluation needs (its Meta-World frames are 480 px).
        lerobot_args: further ``lerobot-train`` options ``name=value``, without the
            leading dashes (``--lerobot-args policy.dropout=0.0 policy.kl_weight=1``);
            they come last, so they override the ones above.
    """

    policy: Literal["act", "diffusion"] = "act"
    data: Path = Path("data/mw-dev")
    out: Path = Path("runs/lerobot-act")
    steps: int = 3000
    batch_size: int = 8
    lr: float | None = None
    seed: int = 0
    checkpoint_every: int = 500
    log_every: int = 50
    num_workers: int = 0
    device: str = "cpu"
    chunk_size: int = 16
    n_action_steps: int = 8
    n_obs_steps: int = 2
    width: int | None = None
    layers: int = 2
    noise_scheduler: Literal["DDIM", "DDPM"] = "DDIM"
    num_inference_steps: int = 10
    resize_images: bool = False
    lerobot_args: tuple[str, ...] = ()

    @property
    def model_width(self) -> int:
        """``width``, or the policy's default."""
        if self.width is not None:
            return self.width
        return 256 if self.policy == "act" else 64

    def validate(self) -> None:
        if self.policy not in ("act", "diffusion"):
            raise ValueError(f"policy must be 'act' or 'diffusion', got {self.policy!r}")
        for name in ("steps", "batch_size", "checkpoint_every", "log_every", "chunk_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("n_action_steps", "n_obs_steps", "model_width", "layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {self.num_workers}")
        if self.lr is not None and not self.lr > 0:
            raise ValueError(f"lr must be > 0 (or None for LeRobot's preset), got {self.lr}")
        if self.device not in ("cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ValueError(f"device must be 'cpu' or 'cuda', got {self.device!r}")
        for arg in self.lerobot_args:
            if "=" not in arg or arg.startswith("-"):
                raise ValueError(
                    f"lerobot_args are lerobot-train options name=value without the dashes "
                    f"(e.g. policy.dropout=0.0), got {arg!r}"
                )
        if self.policy == "act":
            if self.n_action_steps > self.chunk_size:
                raise ValueError(
                    f"n_action_steps={self.n_action_steps} exceeds chunk_size={self.chunk_size}: "
                    "ACT executes at most the chunk it predicts"
                )
            if self.model_width % _act_heads(self.model_width):
                raise ValueError(f"width={self.width} must be a multiple of 64 (or below 64)")
        else:
            limit = self.chunk_size - self.n_obs_steps + 1
            if self.n_action_steps > limit:
                raise ValueError(
                    f"n_action_steps={self.n_action_steps} exceeds chunk_size - n_obs_steps + 1 "
                    f"= {limit}: Diffusion executes actions from the current frame to the "
                    "horizon's end; raise chunk_size or lower n_action_steps"
                )
            if self.chunk_size % 2**self.layers:
                raise ValueError(
                    f"chunk_size={self.chunk_size} (Diffusion's horizon) must be a multiple of "
                    f"2 ** layers = {2**self.layers}"
                )
            if not 1 <= self.num_inference_steps <= _DIFFUSION_TRAIN_TIMESTEPS:
                raise ValueError(
                    f"num_inference_steps must be in 1..{_DIFFUSION_TRAIN_TIMESTEPS}, got "
                    f"{self.num_inference_steps}"
                )

    def to_json(self) -> dict:
        return config_json(self)


def _act_heads(width: int) -> int:
    return max(1, width // 64)


def lerobot_train_args(cfg: TrainLeRobotConfig, output_dir: str | Path) -> list[str]:
    """The ``lerobot-train`` flags of a fresh run of ``cfg`` writing into ``output_dir``."""
    data = Path(cfg.data).absolute()
    args = [
        f"--dataset.repo_id=local/{data.name}",
        f"--dataset.root={data}",
        "--dataset.video_backend=pyav",  # torchcodec finds no FFmpeg here
        f"--output_dir={Path(output_dir).absolute()}",
        f"--job_name=vlar_{cfg.policy}",
        f"--policy.type={cfg.policy}",
        f"--policy.device={cfg.device}",
        "--policy.push_to_hub=false",
        "--wandb.enable=false",
        "--eval_freq=0",
        f"--steps={cfg.steps}",
        f"--batch_size={cfg.batch_size}",
        f"--seed={cfg.seed}",
        f"--save_freq={cfg.checkpoint_every}",
        f"--log_freq={cfg.log_every}",
        f"--num_workers={cfg.num_workers}",
        f"--policy.n_action_steps={cfg.n_action_steps}",
    ]
    if cfg.policy == "act":
        args += [
            "--policy.pretrained_backbone_weights=null",  # the default downloads ImageNet weights
            f"--policy.chunk_size={cfg.chunk_size}",
            f"--policy.dim_model={cfg.model_width}",
            f"--policy.dim_feedforward={4 * cfg.model_width}",
            f"--policy.n_heads={_act_heads(cfg.model_width)}",
            f"--policy.n_encoder_layers={cfg.layers}",
            f"--policy.n_vae_encoder_layers={cfg.layers}",
        ]
        if cfg.lr is not None:
            args += [f"--policy.optimizer_lr={cfg.lr}", f"--policy.optimizer_lr_backbone={cfg.lr}"]
    else:
        down = ", ".join(str(cfg.model_width * 2**i) for i in range(cfg.layers))
        args += [
            "--policy.pretrained_backbone_weights=null",
            f"--policy.horizon={cfg.chunk_size}",
            f"--policy.n_obs_steps={cfg.n_obs_steps}",
            f"--policy.down_dims=[{down}]",
            f"--policy.noise_scheduler_type={cfg.noise_scheduler}",
            f"--policy.num_inference_steps={cfg.num_inference_steps}",
            # the frames whose action window would run past the episode end (LeRobot's rule)
            f"--policy.drop_n_last_frames="
            f"{max(0, cfg.chunk_size - cfg.n_action_steps - cfg.n_obs_steps + 1)}",
        ]
        if cfg.lr is not None:
            args.append(f"--policy.optimizer_lr={cfg.lr}")
    return args + [f"--{arg}" for arg in cfg.lerobot_args]


def _last_checkpoint(lerobot_dir: Path) -> Path | None:
    """The newest complete LeRobot checkpoint of a run (``checkpoints/last`` if valid)."""
    root = lerobot_dir / "checkpoints"
    candidates = [root / "last"] + sorted(
        (p for p in root.glob("[0-9]*") if p.is_dir()), key=lambda p: p.name, reverse=True
    )
    for ckpt in candidates:
        if (ckpt / "pretrained_model" / "train_config.json").is_file() and (
            ckpt / "training_state" / "training_step.json"
        ).is_file():
            return ckpt
    return None


def resume_args(checkpoint: str | Path) -> list[str]:
    """The ``lerobot-train`` flags that resume a run from one of its checkpoints."""
    config = Path(checkpoint).absolute() / "pretrained_model" / "train_config.json"
    return ["--resume=true", f"--config_path={config}"]


def _checkpoint_step(checkpoint: Path) -> int:
    return int(
        json.loads((checkpoint / "training_state" / "training_step.json").read_text())["step"]
    )


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    """Linux: the trainer gets SIGTERM if this process dies (a killed ``vlar`` never
    leaves LeRobot training on in the background)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _run_lerobot(args: list[str], log_path: Path, progress: bool) -> tuple[int, list[float]]:
    """Run LeRobot's trainer; echo its output (progress bar and log lines) if ``progress``
    and append it to ``log_path``. Returns the exit status and the losses it logged."""
    # A subprocess rather than calling lerobot_train.train(cfg) here: LeRobot's config
    # validation reads --config_path (resume) and --policy.path from sys.argv itself, so
    # its resume only works through the command line; and the script reconfigures
    # logging and reseeds the global RNGs, which must not leak into this process.
    env = dict(os.environ)
    env.setdefault("HF_HUB_OFFLINE", "1")
    env.setdefault("HF_DATASETS_OFFLINE", "1")
    env.setdefault("OMP_NUM_THREADS", env.get("VLAR_NUM_THREADS", "1"))
    env["PYTHONUNBUFFERED"] = "1"
    command = [sys.executable, "-m", "lerobot.scripts.lerobot_train", *args]
    preexec = _die_with_parent if sys.platform.startswith("linux") else None
    losses: list[float] = []
    pending = ""
    decoder = codecs.getincrementaldecoder("utf-8")(errors="replace")  # chunks split characters
    with open(log_path, "ab") as log:
        log.write(("$ " + " ".join(command) + "\n").encode())
        proc = subprocess.Popen(
            command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, preexec_fn=preexec
        )
        try:
            while True:
                chunk = os.read(proc.stdout.fileno(), 65536)
                if not chunk:
                    break
                log.write(chunk)
                log.flush()
                if progress:
                    _echo(chunk)
                pending += decoder.decode(chunk)
                *lines, pending = re.split(r"[\r\n]", pending)
                for line in lines:
                    hit = re.search(r" loss:([-+0-9.eE]+|nan|inf)", line)
                    if hit:
                        losses.append(float(hit.group(1)))
        finally:
            if proc.poll() is None:
                proc.terminate()
            rc = proc.wait()
    return rc, losses


def _echo(chunk: bytes) -> None:
    buffer = getattr(sys.stdout, "buffer", None)  # absent when stdout is captured
    if buffer is not None:
        buffer.write(chunk)
    else:
        sys.stdout.write(chunk.decode(errors="replace"))
    sys.stdout.flush()


def _folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def _train_into(cfg: TrainLeRobotConfig, partial: Path, progress: bool) -> None:
    """Run (or resume) LeRobot's trainer in ``partial``, then keep its last
    ``pretrained_model`` and write ``metrics.json`` (the mark of a finished run)."""
    lerobot_dir = partial / LEROBOT_DIR
    checkpoint = _last_checkpoint(lerobot_dir)
    if checkpoint is not None:
        resumed_from = _checkpoint_step(checkpoint)
        args = resume_args(checkpoint)
    else:
        resumed_from = 0
        if lerobot_dir.exists():  # killed before its first checkpoint: start it again
            shutil.rmtree(lerobot_dir)
        args = lerobot_train_args(cfg, lerobot_dir)
    t0 = time.perf_counter()
    log_path = partial / LOG
    rc, losses = (0, []) if resumed_from == cfg.steps else _run_lerobot(args, log_path, progress)
    seconds = time.perf_counter() - t0
    last = _last_checkpoint(lerobot_dir)
    if rc != 0 or last is None or _checkpoint_step(last) != cfg.steps:
        raise RuntimeError(
            f"LeRobot's trainer stopped (exit status {rc}) before step {cfg.steps}; its output "
            f"is in {log_path}. Run the same command again to resume from its last checkpoint"
        )
    model_dir = partial / "pretrained_model"
    tmp = partial / "pretrained_model.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(last / "pretrained_model", tmp)
    shutil.rmtree(model_dir, ignore_errors=True)
    tmp.rename(model_dir)
    if cfg.resize_images:
        size = _dataset_image_size(cfg.data)
        if size is None:
            raise ValueError(f"--resize-images: the dataset {cfg.data} has no image feature")
        add_image_resize(model_dir, size)
    metrics = {
        "policy": cfg.policy,
        "steps": cfg.steps,
        "resumed_from": resumed_from,
        "seconds": seconds,
        "seconds_per_step": seconds / max(1, cfg.steps - resumed_from),
        "last_loss": losses[-1] if losses else None,
        "losses": losses,
        "model_bytes": _folder_bytes(model_dir),
    }
    metrics_tmp = partial / (METRICS + ".tmp")
    metrics_tmp.write_text(json.dumps(metrics, indent=2))
    metrics_tmp.replace(partial / METRICS)
    # LeRobot's checkpoints hold optimiser states (twice the weights each): not kept
    shutil.rmtree(lerobot_dir)


def _dataset_image_size(data: Path) -> tuple[int, int] | None:
    """(height, width) of the dataset's ``observation.image``, from its ``info.json``."""
    features = json.loads((Path(data) / "meta" / "info.json").read_text())["features"]
    image = features.get("observation.image")
    return None if image is None else (int(image["shape"][0]), int(image["shape"][1]))


def train_lerobot(cfg: TrainLeRobotConfig, *, progress: bool = True) -> dict:
    """Train (or resume) ``cfg`` with LeRobot's trainer; returns what it did and where."""
    cfg.validate()
    data = Path(cfg.data)
    if not (data / "meta" / "info.json").is_file():
        raise FileNotFoundError(
            f"{data} is not a LeRobot dataset folder (no meta/info.json); make one with "
            "`vlar collect --out DIR`"
        )
    check_dataset_files(data)  # a missing or truncated file: named, not "cannot download"
    run = RunDir.for_config(cfg, RUN_CONFIG, data=cfg.data)
    model_dir, metrics_path = run.partial / "pretrained_model", run.partial / METRICS
    if not (metrics_path.is_file() and model_dir.is_dir()):  # else: done, killed at the end
        _train_into(cfg, run.partial, progress)
    metrics = json.loads(metrics_path.read_text())
    shutil.rmtree(run.partial / LEROBOT_DIR, ignore_errors=True)  # if killed before it went
    out = run.finish()
    return {"out": str(out), "pretrained_model": str(out / "pretrained_model"), **metrics}
