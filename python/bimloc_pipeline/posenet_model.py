"""PoseNet: a CNN backbone with PoseNet's regressors, its training presets, and the export wrapper.

The network (Kendall et al. 2015) is a backbone whose classifier is replaced by a fully
connected layer and two heads: 3 units for the position and 4 for the quaternion. It predicts
*normalised* positions, ``(x - centre) / scale`` with the centre and scale of the training
positions. :class:`ExportedPoseNet` undoes that inside the graph and unit-normalises the
quaternion, so the ONNX file outputs world metres and ``qw,qx,qy,qz`` (contract posenet-v1).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torchvision.models as tvm  # at import: loaded after bpy has rendered, torchvision segfaults
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
BACKBONES = ("googlenet", "mobilenet_v3_small", "mobilenet_v3_large", "resnet18")


@dataclass(frozen=True)
class TrainPreset:
    """Everything that defines a training run (CLI flags override single fields)."""

    name: str
    backbone: str = "mobilenet_v3_small"
    input_size: int = 160
    """The network input is ``input_size`` square; images are resized ignoring their aspect, as
    the service does."""
    fc_units: int = 1024
    """The fully connected layer before the heads (PoseNet: 2048)."""
    dropout: float = 0.2
    epochs: int = 20
    max_steps: int | None = None
    """Stop after this many optimiser steps in all (tests)."""
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-4
    loss: str = "beta"
    """``beta`` (PoseNet 2015) or ``learned`` (s_x, s_q of Kendall & Cipolla 2017)."""
    beta: float | None = None
    """Weight of the quaternion term, for positions in metres. ``None``: ``beta_per_scale`` times
    the spread (RMS distance from the centre) of the training positions, i.e. scaled to the
    building. The paper cites 250-2000 outdoors."""
    beta_per_scale: float = 10.0
    s_x_init: float = 0.0
    s_q_init: float = -3.0
    semantic: bool = True
    """Also train on the semantic renders (colour-coded by class) as extra samples."""
    augment: bool = True
    augment_strength: float = 1.0
    """Scales the photometric ranges (brightness and contrast 1±0.4, saturation 1±0.5, white
    balance 1±0.15, noise σ up to 0.04, blur on 40 % of samples). Strong colour jitter hides the
    per-room tints that a network trained from scratch leans on first."""
    crop_scale: tuple[float, float] = (0.8, 1.0)
    """Random crops keep this fraction of the width and height; the quaternion label is turned
    towards the crop centre (see ``posenet_data``)."""
    split_seed: int = 0
    seed: int = 0

    def tag(self) -> str:
        """The name that files and the ``bimloc.preset`` metadata carry."""
        loss = f"b{self.beta:g}" if (self.loss == "beta" and self.beta is not None) else self.loss
        if self.loss == "beta" and self.beta is None:
            loss = "bauto"
        return f"posenet-{self.name}-{self.backbone}-{self.input_size}-{loss}"


TRAIN_PRESETS: dict[str, TrainPreset] = {
    p.name: p
    for p in (
        # tests: a few steps at 64 px, seconds on a CPU
        TrainPreset(
            name="tiny",
            backbone="mobilenet_v3_small",
            input_size=64,
            fc_units=128,
            epochs=20,
            batch_size=8,
            lr=2e-3,
        ),
        # 2-core CPU: about 25 minutes on the Institute demo set (1133 train frames x rgb+semantic)
        TrainPreset(
            name="cpu",
            backbone="mobilenet_v3_small",
            input_size=128,
            fc_units=1024,
            epochs=14,
            batch_size=32,
            lr=2e-3,
            # from scratch, beta_per_scale 10 and the learned loss left the positions at their mean
            # for 16 epochs, and full-strength colour jitter stalled learning too (python/README.md)
            beta_per_scale=1.0,
            augment_strength=0.3,
            crop_scale=(0.9, 1.0),
        ),
        # the paper: GoogLeNet at 224, FC 2048, long; for a machine with a GPU
        TrainPreset(
            name="paper",
            backbone="googlenet",
            input_size=224,
            fc_units=2048,
            epochs=200,
            batch_size=64,
            lr=1e-4,
            dropout=0.5,
        ),
    )
}


def get_train_preset(name: str, **overrides) -> TrainPreset:
    if name not in TRAIN_PRESETS:
        raise KeyError(f"unknown training preset {name!r} (have {', '.join(TRAIN_PRESETS)})")
    fields = {k: v for k, v in overrides.items() if v is not None}
    return dataclasses.replace(TRAIN_PRESETS[name], **fields)


def _backbone(name: str, init_weights: bool) -> tuple[nn.Module, int]:
    """A torchvision backbone without its classifier, and its feature width. Never downloads."""
    if name == "googlenet":
        # transform_input re-normalises ImageNet-normalised input the way torchvision's pretrained
        # GoogLeNet expects; only meaningful with pretrained weights.
        m = tvm.googlenet(weights=None, aux_logits=False, init_weights=True, transform_input=init_weights)
        m.fc = nn.Identity()
        m.dropout = nn.Identity()
        return m, 1024
    if name in ("mobilenet_v3_small", "mobilenet_v3_large"):
        m = getattr(tvm, name)(weights=None)
        width = m.classifier[0].in_features
        m.classifier = nn.Identity()
        return m, width
    if name == "resnet18":
        m = tvm.resnet18(weights=None)
        m.fc = nn.Identity()
        return m, 512
    raise ValueError(f"unknown backbone {name!r} (have {', '.join(BACKBONES)})")


class PoseNet(nn.Module):
    """Backbone -> FC -> (position [N,3] normalised, quaternion [N,4] not normalised)."""

    def __init__(self, backbone: str, fc_units: int = 2048, dropout: float = 0.5, init_weights: bool = False):
        super().__init__()
        self.backbone, width = _backbone(backbone, init_weights)
        self.fc = nn.Sequential(nn.Linear(width, fc_units), nn.ReLU(inplace=True), nn.Dropout(dropout))
        self.fc_xyz = nn.Linear(fc_units, 3)
        self.fc_wpqr = nn.Linear(fc_units, 4)
        nn.init.normal_(self.fc_xyz.weight, std=0.01)
        nn.init.zeros_(self.fc_xyz.bias)
        nn.init.normal_(self.fc_wpqr.weight, std=0.01)
        with torch.no_grad():  # start at the identity-ish quaternion, never at zero
            self.fc_wpqr.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]))

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.fc(self.backbone(image))
        return self.fc_xyz(f), self.fc_wpqr(f)


def load_init_weights(model: PoseNet, path) -> dict:
    """Load a local state dict (a torchvision ImageNet checkpoint, or one of ours) into the
    backbone; classifier weights and shape mismatches are skipped. Returns what was loaded."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "model" in state:
        state = state["model"]
    own = model.backbone.state_dict()
    prefixed = any(k.startswith("backbone.") for k in state)
    picked = {}
    for k, v in state.items():
        key = k[len("backbone.") :] if prefixed and k.startswith("backbone.") else k
        if key in own and own[key].shape == v.shape:
            picked[key] = v
    model.backbone.load_state_dict(picked, strict=False)
    return {"file": str(path), "tensors_loaded": len(picked), "tensors_in_backbone": len(own)}


class ExportedPoseNet(nn.Module):
    """What goes into the ONNX graph: metres out, unit quaternion (``qw >= 0``) out."""

    def __init__(self, net: PoseNet, centre, scale: float):
        super().__init__()
        self.net = net
        self.register_buffer("centre", torch.as_tensor(centre, dtype=torch.float32).reshape(1, 3))
        self.register_buffer("scale", torch.tensor(float(scale), dtype=torch.float32))

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        p, q = self.net(image)
        position = p * self.scale + self.centre
        q = q / torch.sqrt((q * q).sum(dim=1, keepdim=True) + 1e-12)
        sign = torch.where(q[:, :1] < 0, -torch.ones_like(q[:, :1]), torch.ones_like(q[:, :1]))
        return position, q * sign
