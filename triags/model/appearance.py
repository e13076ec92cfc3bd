"""Per-image appearance models, used only inside the training L1 (never at test time).

* :class:`DecoupledAppearance` (GOF): a per-image 64-d embedding and a small CNN that
  maps a 1/32-scale copy of the render to a full-size multiplicative colour map.
* :class:`ExposureModel` (PGSR's AppModel): per-image affine exposure ``exp(a) I + b``.
  TriaGS builds it but no loss reads it; here, when enabled, it is applied in the L1 term as PGSR
  does (a deliberate deviation: a flag that does nothing is worse than either choice).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["DecoupledAppearance", "ExposureModel"]


class DecoupledAppearance(nn.Module):
    """GOF's decoupled appearance network.

    Args:
        num_images: number of training images (embedding rows; index = camera uid).
        embed_dim: embedding size (64).
    """

    def __init__(self, num_images: int, embed_dim: int = 64):
        super().__init__()
        self.embeddings = nn.Embedding(max(1, num_images), embed_dim)
        nn.init.normal_(self.embeddings.weight, 0.0, 1e-4)
        self.conv1 = nn.Conv2d(3 + embed_dim, 256, 3, padding=1)
        # each stage: PixelShuffle(2) divides channels by 4, then a conv halves them
        chans = [256, 128, 64, 32, 16]
        self.ups = nn.ModuleList(
            nn.Conv2d(chans[i] // 4, chans[i + 1], 3, padding=1) for i in range(4)
        )
        self.conv_out1 = nn.Conv2d(16, 16, 3, padding=1)
        self.conv_out2 = nn.Conv2d(16, 3, 3, padding=1)
        # NHWC kernels: oneDNN's are ~30% faster here at 16 channels (the same sums to 1e-7)
        self.to(memory_format=torch.channels_last)

    def forward(self, image: torch.Tensor, uid: int) -> torch.Tensor:
        """(H, W, 3) render -> (h, w, 3) map in (0, 1) for its centre crop to multiples of 32."""
        img = _crop32(image).permute(2, 0, 1)[None]  # (1, 3, h, w)
        h, w = img.shape[-2:]
        small = F.interpolate(img, size=(h // 32, w // 32), mode="bilinear", align_corners=True)
        emb = self.embeddings.weight[uid % self.embeddings.num_embeddings]
        x = torch.cat([small, emb[None, :, None, None].expand(1, -1, h // 32, w // 32)], dim=1)
        x = F.relu(self.conv1(x))
        for conv in self.ups:
            x = F.relu(conv(F.pixel_shuffle(x, 2)))
        x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=True)
        x = F.relu(self.conv_out1(x))
        return torch.sigmoid(self.conv_out2(x))[0].permute(1, 2, 0)

    def l1(self, render: torch.Tensor, gt: torch.Tensor, uid: int) -> torch.Tensor:
        """L1 between the mapped centre crop of ``render`` and the same crop of ``gt``."""
        crop = _crop32(render)
        if crop.shape[0] < 32 or crop.shape[1] < 32:  # too small for the network: plain L1
            return (render - gt).abs().mean()
        return (self.forward(render, uid) * crop - _crop32(gt)).abs().mean()


def _crop32(img: torch.Tensor) -> torch.Tensor:
    H, W = img.shape[:2]
    h, w = H // 32 * 32, W // 32 * 32
    top, left = (H - h) // 2, (W - w) // 2
    return img[top : top + h, left : left + w]


class ExposureModel(nn.Module):
    """Per-image exposure ``exp(a_i) I + b_i`` (PGSR)."""

    def __init__(self, num_images: int):
        super().__init__()
        self.ab = nn.Parameter(torch.zeros(max(1, num_images), 2))

    def forward(self, image: torch.Tensor, uid: int) -> torch.Tensor:
        a, b = self.ab[uid % self.ab.shape[0]]
        return torch.exp(a) * image + b
