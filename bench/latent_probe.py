"""How much task progress an image world model's latent holds, and how much its head reads.

For each saved :class:`~vlar_torchrl.world_models.ImageWorldModel` (trained with
``--model.progress-head``), on the keyframes of a demonstration dataset (the value's
progress labels, :func:`~vlar_torchrl.values.progress_labels`, pixel change 0.01):

* ``latent std``: the spread of the encoded latent over frames (mean over its dims; near
  0 when the latent does not depend on the frame);
* ``head``: the model's own progress head, its output's spread and its Spearman
  correlation with progress on the held-out episodes (every 5th);
* ``probe``: a fresh MLP of the head's shape fitted (seeded, 2000 Adam steps of 64) on the
  frozen latents of the other episodes, its held-out Spearman: what the latent holds.

    python bench/latent_probe.py --data bench_runs/main-table/demos \\
        --models bench_runs/value-ablation/image-world-model [more folders]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
from torch import nn  # noqa: E402
from vlar_torchrl.trainers.value import spearman  # noqa: E402

from vlar_torchrl.data import read_images  # noqa: E402
from vlar_torchrl.values import progress_labels  # noqa: E402
from vlar_torchrl.world_models import ImageWorldModel  # noqa: E402


def probe(latent, label, train, hidden: int, steps: int = 2000) -> nn.Module:
    torch.manual_seed(0)
    head = nn.Sequential(
        nn.Linear(latent.shape[1], hidden), nn.LayerNorm(hidden), nn.SiLU(), nn.Linear(hidden, 1)
    )
    optim = torch.optim.Adam(head.parameters(), lr=6e-4)
    z, y = latent[train], label[train]
    g = torch.Generator().manual_seed(0)
    for _ in range(steps):
        batch = torch.randint(0, z.shape[0], (64,), generator=g)
        loss = ((torch.sigmoid(head(z[batch]).squeeze(-1)) - y[batch]) ** 2).mean()
        optim.zero_grad()
        loss.backward()
        optim.step()
    return head


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--models", type=Path, nargs="+", required=True)
    args = parser.parse_args()
    torch.set_num_threads(int(os.environ.get("VLAR_NUM_THREADS", "1")))
    cols = read_images(args.data, "observation.image")
    images, episode = cols["observation.image"], cols["episode_index"]
    index, label = progress_labels(images, episode, 0.01)
    held = episode[index] % 5 == 0
    print(f"{index.numel()} keyframes of {int(episode.unique().numel())} episodes")
    print(f"{'model':<60} {'latent std':>10} {'head std':>9} {'head rho':>9} {'probe rho':>9}")
    for folder in args.models:
        nets = ImageWorldModel.from_pretrained(folder).networks.eval()
        with torch.no_grad():
            latent = torch.cat([nets.encode(images[i]) for i in index.split(512)])
            own = torch.sigmoid(nets.progress_logit(latent))
        fitted = probe(latent, label, ~held, nets.config.hidden)
        with torch.no_grad():
            probed = torch.sigmoid(fitted(latent[held]).squeeze(-1))
        print(
            f"{str(folder):<60} {latent.std(0).mean().item():>10.4f} "
            f"{own.std().item():>9.4f} {spearman(own[held], label[held]):>9.3f} "
            f"{spearman(probed, label[held]):>9.3f}"
        )


if __name__ == "__main__":
    main()
