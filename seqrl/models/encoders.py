"""Observation encoders: a head's state embedding is a linear layer for vectors, the Nature-DQN CNN for images.

`state_encoder` picks one by the data (`encoder="auto"`) or as the config names it. The CNN runs once per
frame stack: inputs [..., *input_shape] are flattened to one batch of images, encoded together and
reshaped back, so a window of K steps costs K image passes, not one per token.
"""

from __future__ import annotations

import torch
from torch import nn

from seqrl.config import ENCODERS, check_choice
from seqrl.data.spec import DataSpec
from seqrl.errors import SeqrlError

PIXEL_SCALE = 255.0  # uint8 frames are divided by this before the CNN
# Nature DQN (Mnih et al., 2015), as the DT paper's Atari code uses it: (out channels, kernel, stride) per layer
NATURE_CNN_LAYERS = ((32, 8, 4), (64, 4, 2), (64, 3, 1))


def image_channels(input_shape: tuple[int, ...]) -> tuple[int, int, int, bool]:
    """(channels, height, width, channels_last) of an image input: [H, W] is one channel; [C, H, W] unless
    the last dimension is 1, 3 or 4 and the first is not (then [H, W, C], as RGB envs give them)."""
    if len(input_shape) == 2:
        return 1, input_shape[0], input_shape[1], False
    c, h, w = input_shape
    if w in (1, 3, 4) and c not in (1, 3, 4):
        return w, c, h, True
    return c, h, w, False


OUTPUT_ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU}  # DT's token (its paper's Atari code); DQN's features


class NatureCNN(nn.Module):
    """uint8 images [..., *input_shape] -> features [..., out_dim]: three ReLU convolutions, a linear layer and
    `output` (tanh bounds a transformer token, as the DT paper's Atari encoder; relu: the Nature DQN's hidden
    layer, for an MLP head)."""

    def __init__(self, input_shape: tuple[int, ...], out_dim: int, output: str = "tanh"):
        super().__init__()
        self.input_shape = tuple(input_shape)
        channels, height, width, self.channels_last = image_channels(self.input_shape)
        layers: list[nn.Module] = []
        for out_channels, kernel, stride in NATURE_CNN_LAYERS:
            if height < kernel or width < kernel:
                raise SeqrlError(f"images of shape {self.input_shape} are too small for the Nature CNN (a "
                                 f"{kernel}x{kernel} convolution meets {height}x{width}); use frames of at least "
                                 "36x36")
            layers += [nn.Conv2d(channels, out_channels, kernel, stride), nn.ReLU()]
            channels, height, width = out_channels, (height - kernel) // stride + 1, (width - kernel) // stride + 1
        self.convs = nn.Sequential(*layers)
        self.linear = nn.Linear(channels * height * width, out_dim)
        self.output = OUTPUT_ACTIVATIONS[output]()

    def forward(self, images: torch.Tensor) -> torch.Tensor:  # [..., *input_shape] uint8
        lead = images.shape[: images.ndim - len(self.input_shape)]
        x = images.reshape(-1, *self.input_shape).float() / PIXEL_SCALE
        if self.channels_last:
            x = x.permute(0, 3, 1, 2)
        elif x.ndim == 3:
            x = x.unsqueeze(1)
        features = self.convs(x).flatten(1)
        return self.output(self.linear(features)).reshape(*lead, -1)


def encoder_kind(encoder: str, spec: DataSpec) -> str:
    """The config's `encoder` resolved against the data: "linear" (vectors) or "nature_cnn" (images)."""
    check_choice(encoder, ENCODERS, "--encoder")
    kind = ("nature_cnn" if spec.is_image else "linear") if encoder == "auto" else encoder
    if kind == "nature_cnn" and not spec.is_image:
        raise SeqrlError(f"--encoder nature_cnn needs image observations; this data has vectors of "
                         f"{spec.obs_dim} values")
    if kind == "linear" and spec.is_image:
        raise SeqrlError(f"--encoder linear takes vector observations; this data has images of shape "
                         f"{tuple(spec.obs_shape)} (use auto or nature_cnn)")
    return kind


def state_encoder(encoder: str, spec: DataSpec, out_dim: int) -> nn.Module:
    """The module that embeds observations: nn.Linear(obs_dim, out_dim) on normalized vectors, or NatureCNN."""
    if encoder_kind(encoder, spec) == "nature_cnn":
        return NatureCNN(spec.input_shape, out_dim)
    return nn.Linear(spec.obs_dim, out_dim)
