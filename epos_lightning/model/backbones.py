"""Backbones of the EPOS network: torchvision's ResNet-50/101 (output stride 8 by dilation) and MobileNetV3-Large
(dilated, output stride 16), timm's EfficientNet-Lite0/1/2 (:mod:`epos_lightning.model.efficientnet_lite`), split
into stages that give the stride-4 and the encoder features, and backbone weights read from a local file (nothing
is downloaded). Written by hand: the stage split and the checked weight loading."""

from __future__ import annotations

import os
from typing import Literal

import torch
from torch import nn
from torchvision.models import mobilenet_v3_large, resnet50, resnet101

from epos_lightning.model.efficientnet_lite import LITE_BACKBONES, build_efficientnet_lite, lite_stages

BackboneName = Literal["resnet50", "resnet101", "mobilenet_v3_large", "efficientnet_lite0", "efficientnet_lite1",
                       "efficientnet_lite2"]
BACKBONES: tuple[str, ...] = ("resnet50", "resnet101", "mobilenet_v3_large", *LITE_BACKBONES)

#: ImageNet statistics the torchvision backbones were trained with (the EfficientNet-Lite ones are LITE_MEAN /
#: LITE_STD); the input contract is RGB in [0, 1].
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Backbone(nn.Module):
    """A torchvision or timm backbone split into stages; returns the stride-4 and the encoder features.

    ``output_stride`` (8, 16 or 32) is a choice for EfficientNet-Lite only; the others have a fixed one, and ``None``
    takes the backbone's default.
    """

    def __init__(self, name: str, state: dict[str, torch.Tensor] | None = None, source: str = "",
                 output_stride: int | None = None):
        super().__init__()
        if name in ("resnet50", "resnet101"):
            builder = resnet50 if name == "resnet50" else resnet101
            net = builder(weights=None, replace_stride_with_dilation=[False, True, True])
            if state is not None:
                load_backbone_weights(net, state, source)
            self.stages = nn.ModuleList([
                nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool),  # stride 4 (with the pool)
                net.layer1,  # stride 4, 256 ch: the low-level feature
                net.layer2,  # stride 8
                net.layer3,  # stride 8 (dilated)
                net.layer4,  # stride 8 (dilated), 2048 ch
            ])
            self.low_stage, self.low_channels, self.out_channels, self.output_stride = 1, 256, 2048, 8
        elif name == "mobilenet_v3_large":
            net = mobilenet_v3_large(weights=None, dilated=True)
            if state is not None:
                load_backbone_weights(net, state, source)
            f = net.features
            self.stages = nn.ModuleList([
                f[0:2],  # stride 2
                f[2:4],  # stride 4, 24 ch: the low-level feature
                f[4:7],  # stride 8
                f[7:13],  # stride 16
                f[13:],  # stride 16 (dilated), 960 ch
            ])
            self.low_stage, self.low_channels, self.out_channels, self.output_stride = 1, 24, 960, 16
        elif name in LITE_BACKBONES:
            output_stride = 16 if output_stride is None else output_stride
            if output_stride not in (8, 16, 32):
                raise ValueError(f"output_stride: expected 8, 16 or 32 for {name}, got {output_stride!r}")
            net = build_efficientnet_lite(name, output_stride, state, source)
            self.stages, self.low_channels, self.out_channels = lite_stages(net)
            self.low_stage, self.output_stride = 1, output_stride
        else:
            raise ValueError(f"backbone: expected one of {BACKBONES}, got {name!r}")
        if output_stride is not None and output_stride != self.output_stride:
            raise ValueError(f"output_stride: {name} has a fixed output stride of {self.output_stride}, "
                             f"got {output_stride!r}")

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        low = None
        for s, stage in enumerate(self.stages):
            x = stage(x)
            if s == self.low_stage:
                low = x
        return low, x


def read_backbone_weights(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Read a local state dict (optionally wrapped under ``state_dict`` or ``model``); never downloads."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"weights: file not found: {path!r} (weights are never downloaded; pass a local file)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated, not written by torch.save, or pickled objects beyond tensors
        raise ValueError(f"weights: {path!r} cannot be read as a state dict ({type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''})") from e
    for key in ("state_dict", "model"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict):
        raise ValueError(f"weights: {path!r} does not hold a state dict")
    return state


def load_backbone_weights(net: nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """Load a state dict into a torchvision backbone.

    Accepts a torchvision classification checkpoint (classifier keys are ignored) or a torchvision segmentation
    checkpoint (keys under ``backbone.``; for MobileNetV3 these lack the ``features.`` prefix). Every backbone
    tensor must be found with its shape; otherwise a ``ValueError`` names the file and what is wrong.
    """
    if any(k.startswith("backbone.") for k in state):
        state = {k[len("backbone."):]: v for k, v in state.items() if k.startswith("backbone.")}
        if hasattr(net, "features") and not any(k.startswith("features.") for k in state):
            state = {"features." + k: v for k, v in state.items()}
    own = net.state_dict()
    # The classifier of a classification network is not part of the backbone.
    needed = [k for k in own if not k.startswith(("fc.", "classifier."))]
    missing = [k for k in needed if k not in state]
    if missing:
        raise ValueError(f"weights: {source!r} lacks {len(missing)} backbone tensors, e.g. {missing[:3]}")
    bad = [k for k in needed if state[k].shape != own[k].shape]
    if bad:
        raise ValueError(f"weights: {source!r} has tensors of the wrong shape, e.g. {bad[0]}: "
                         f"{tuple(state[bad[0]].shape)} vs {tuple(own[bad[0]].shape)}")
    net.load_state_dict({k: state[k] for k in needed}, strict=False)
