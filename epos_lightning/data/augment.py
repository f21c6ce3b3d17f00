"""Photometric augmentation of image batches on their own device (kornia.augmentation): brightness, contrast,
saturation and hue jitter, Gaussian blur and Gaussian noise, as the paper lists them. Geometry is untouched, so the
GT maps stay valid."""

from __future__ import annotations

import kornia.augmentation as KA
import torch
from torch import nn


class PhotometricAugmentation(nn.Module):
    """Random photometric changes of a (B, 3, H, W) batch in [0, 1]; each image gets its own parameters.

    Args:
        brightness, contrast, saturation: maximal relative change (e.g. 0.3 means factors in [0.7, 1.3]).
        hue: maximal hue shift as a fraction of the circle (kornia's convention, in [0, 0.5]).
        blur_sigma: (min, max) Gaussian blur sigma in px, applied with probability ``p_blur``.
        noise_std: standard deviation of additive Gaussian noise, applied with probability ``p_noise``.
    """

    def __init__(self, brightness: float = 0.3, contrast: float = 0.3, saturation: float = 0.3, hue: float = 0.05,
                 blur_sigma: tuple[float, float] = (0.1, 1.5), p_blur: float = 0.5, noise_std: float = 0.03,
                 p_noise: float = 0.5):
        super().__init__()
        self.ops = nn.Sequential(
            KA.ColorJiggle(brightness=brightness, contrast=contrast, saturation=saturation, hue=hue, p=1.0),
            KA.RandomGaussianBlur(kernel_size=(5, 5), sigma=blur_sigma, p=p_blur),
            KA.RandomGaussianNoise(mean=0.0, std=noise_std, p=p_noise),
        )

    @torch.no_grad()
    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Shape: (B, 3, H, W) -> (B, 3, H, W), clipped to [0, 1]."""
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images: expected shape (B, 3, H, W), got {tuple(images.shape)}")
        return self.ops(images).clamp_(0.0, 1.0)
