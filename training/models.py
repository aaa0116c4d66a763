"""The networks shared by pre-training and the downstream policy.

- :class:`FrameEncoder` (p_φ + 512-d projection): one RGB frame -> one token. Normalization (the
  contract's mean/std) is inside, so the exported graph takes raw pixels.
- :class:`HistoryEncoder`: the image TransformerEncoder over τP frame tokens with a learned context
  token and positional encoding -> Z^i (the context token's output). The pretext model's "GoalIn"
  ablation builds it with τP + 1 tokens and appends the goal-image token.
- :class:`PolicyModel`: frame encoder + history encoder + goal MLP on the polar goal + MLP head ->
  τF x 2 normalized actions. Its ``encode`` / ``decode`` split is the streaming pair the export
  writes as ``encoder.onnx`` / ``head.onnx``.

Backbones: ``resnet50`` ("VANP-50"), ``resnet18`` ("VANP-18"), and ``small`` (a 4-conv CNN that trains
in minutes on 2 CPU cores, for tests and the default model). Kaiming-normal initialization.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from export.contract import InputSpec
from training.errors import ConfigError

BACKBONES = ("small", "resnet18", "resnet50")
POOLS = ("avg", "grid", "attn")


@dataclass
class EncoderConfig:
    """Sizes of the vision side (frame encoder + history Transformer)."""

    backbone: str = "resnet50"  # small | resnet18 | resnet50
    embed_dim: int = 512  # token size d (paper: 512)
    n_layers: int = 4  # history Transformer layers (paper: 4)
    n_heads: int = 4  # attention heads (paper: 4)
    ff_dim: int = 2048  # Transformer feed-forward width
    dropout: float = 0.1
    small_width: int = 32  # channels of the first conv of the ``small`` backbone (doubles per stage)
    imagenet_weights: str | None = None  # path to torchvision ResNet weights (.pth), or None
    # How p_φ's last feature map becomes one vector. avg: global average (the paper's ResNet; throws away
    # *where* a feature is); grid: average over a pool_grid (rows, cols) lattice, concatenated (keeps a coarse
    # layout: left / centre / right); attn: pool_heads softmax-attention maps over the positions, each
    # returning the attended feature *and* the attended (x, y) image coordinate (so "where" survives).
    pool: str = "avg"
    pool_grid: tuple[int, int] = (2, 3)  # grid: (rows, cols) of the pooled lattice
    pool_heads: int = 4  # attn: attention maps

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ConfigError(f"model.backbone must be one of {BACKBONES}, got {self.backbone!r}")
        if self.embed_dim <= 0 or self.embed_dim % self.n_heads != 0:
            raise ConfigError(
                f"model.embed_dim ({self.embed_dim}) must be positive and divisible by model.n_heads ({self.n_heads})"
            )
        if self.n_layers < 1 or self.ff_dim < 1:
            raise ConfigError("model.n_layers and model.ff_dim must be >= 1")
        if self.pool not in POOLS:
            raise ConfigError(f"model.encoder.pool must be one of {POOLS}, got {self.pool!r}")
        if len(self.pool_grid) != 2 or min(self.pool_grid) < 1 or self.pool_heads < 1:
            raise ConfigError(
                f"model.encoder.pool_grid must be two positive ints and pool_heads >= 1, got "
                f"{list(self.pool_grid)}, {self.pool_heads}"
            )


def kaiming_init(module: nn.Module) -> None:
    """Kaiming-normal weights, zero biases, for convs and linears (the paper's initialization)."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d | nn.Linear):
            nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)


def kaiming_transformer(module: nn.Module) -> None:
    """Kaiming-normal linears (FFN, attention output) and attention input projections; zero biases.

    The scheme the paper states for "all deep networks"; the pretext model's Transformers and the policy's
    history Transformer (random init) both start from it, so a random-encoder baseline is initialized
    the way VANP's Transformer was before pre-training.
    """
    kaiming_init(module)
    for m in module.modules():
        if isinstance(m, nn.MultiheadAttention) and m.in_proj_weight is not None:
            nn.init.kaiming_normal_(m.in_proj_weight, nonlinearity="relu")  # fan_in = d for q, k and v alike
            if m.in_proj_bias is not None:
                nn.init.zeros_(m.in_proj_bias)


def seeded(seed: int, salt: int, build: Any) -> Any:
    """``build()`` under torch's global RNG seeded by (seed, salt), the caller's RNG state untouched.

    Gives every named part of a model its own stream: two models built with the same seed get the same
    goal MLP / head / history weights whatever else they contain (goal-only vs image policies).
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed((int(seed) * 1_000_003 + int(salt)) % (2**63 - 1))
        return build()


def make_backbone(cfg: EncoderConfig, spatial: bool = False) -> tuple[nn.Module, int]:
    """p_φ without its classification head -> (module, F).

    The module maps (B, 3, H, W) to (B, F) after global average pooling, or, with ``spatial``, to the
    last feature map (B, F, h, w) before any pooling (for the ``grid`` / ``attn`` pools). The avg layout
    (and so its state-dict keys) is the one every earlier checkpoint has.
    """
    if cfg.backbone == "small":
        w = cfg.small_width
        chans = [3, w, 2 * w, 4 * w, 8 * w]
        layers: list[nn.Module] = []
        for cin, cout in zip(chans[:-1], chans[1:], strict=True):
            layers += [nn.Conv2d(cin, cout, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]
        net = nn.Sequential(*layers) if spatial else nn.Sequential(*layers, nn.AdaptiveAvgPool2d(1), nn.Flatten())
        kaiming_init(net)
        return net, chans[-1]
    import torchvision

    ctor = getattr(torchvision.models, cfg.backbone)
    net = ctor(weights=None)
    kaiming_init(net)
    if cfg.imagenet_weights:
        load_imagenet_weights(net, cfg.imagenet_weights, cfg.backbone)
    feat = net.fc.in_features
    net.fc = nn.Identity()
    if spatial:
        return ResNetTrunk(net), feat
    return net, feat


class ResNetTrunk(nn.Module):
    """A torchvision ResNet up to layer4: (B, 3, H, W) -> (B, F, h, w), no pooling (keys stay ``net.*``)."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = self.net
        x = n.maxpool(n.relu(n.bn1(n.conv1(x))))
        return n.layer4(n.layer3(n.layer2(n.layer1(x))))


class SpatialPool(nn.Module):
    """(B, C, h, w) feature map -> (B, out_dim) keeping *where* features are (``grid`` or ``attn``).

    - grid: adaptive average over a (rows, cols) lattice, flattened: out_dim = C·rows·cols.
    - attn: k = heads learned 1x1-conv score maps, softmax over the h·w positions; each head returns the
      attention-weighted feature and the attention-weighted (x, y) coordinate in [-1, 1]:
      out_dim = k·(C + 2). The coordinates are what make an obstacle on the left differ from one on the right.
    """

    def __init__(self, kind: str, channels: int, grid: tuple[int, int] = (2, 3), heads: int = 4) -> None:
        super().__init__()
        if kind not in ("grid", "attn"):
            raise ValueError(f"SpatialPool kind must be grid or attn, got {kind!r}")
        self.kind = kind
        self.grid = (int(grid[0]), int(grid[1]))
        self.heads = heads
        if kind == "grid":
            self.out_dim = channels * self.grid[0] * self.grid[1]
        else:
            self.score = nn.Conv2d(channels, heads, 1)
            nn.init.normal_(self.score.weight, std=0.02)  # near-uniform attention at the start
            nn.init.zeros_(self.score.bias)
            self.out_dim = heads * (channels + 2)

    def forward(self, fmap: torch.Tensor) -> torch.Tensor:
        """(B, C, h, w) -> (B, out_dim)."""
        if self.kind == "grid":
            # AdaptiveAvgPool2d's bins (start floor(i·h/n), end ceil((i+1)·h/n)) as static slices: the ONNX
            # exporters refuse adaptive pooling whose output does not divide the input (7 x 8 -> 2 x 3).
            h, w = fmap.shape[-2:]
            rows, cols = self.grid
            cells = [
                fmap[:, :, (i * h) // rows : -((-(i + 1) * h) // rows), (j * w) // cols : -((-(j + 1) * w) // cols)].mean(dim=(2, 3))
                for i in range(rows)
                for j in range(cols)
            ]  # rows·cols x (B, C)
            return torch.stack(cells, dim=-1).flatten(1)  # (B, C, rows·cols) -> (B, C·rows·cols)
        b, c, h, w = fmap.shape
        ys = torch.linspace(-1.0, 1.0, h, device=fmap.device, dtype=fmap.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=fmap.device, dtype=fmap.dtype)
        coords = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), dim=0)  # (2, h, w): x then y
        feats = torch.cat([fmap, coords.expand(b, -1, -1, -1)], dim=1).flatten(2)  # (B, C+2, h·w)
        attn = self.score(fmap).flatten(2).softmax(dim=-1)  # (B, k, h·w)
        pooled = torch.einsum("bkn,bcn->bkc", attn, feats)  # (B, k, C+2)
        return pooled.flatten(1)  # (B, k·(C+2))


def load_imagenet_weights(net: nn.Module, path: str, backbone: str) -> None:
    """Load torchvision ImageNet weights from a local file; nothing is downloaded."""
    p = Path(path).expanduser()
    if not p.is_file():
        hint = {
            "resnet18": "ResNet18_Weights.IMAGENET1K_V1",
            "resnet50": "ResNet50_Weights.IMAGENET1K_V2",
        }.get(backbone, "the matching torchvision weights")
        raise ConfigError(
            f"ImageNet weights not found at {p}: vanp never downloads them; fetch torchvision's {hint} "
            f"on a networked machine (e.g. torchvision.models.{hint.split('_')[0].lower()}(weights='DEFAULT') caches it "
            f"under ~/.cache/torch/hub/checkpoints/) and pass its .pth path as model.encoder.imagenet_weights"
        )
    state = torch.load(p, map_location="cpu", weights_only=True)
    missing, unexpected = net.load_state_dict(state, strict=False)
    if [k for k in missing if not k.startswith("fc.")] or unexpected:
        raise ConfigError(f"{p}: not {backbone} weights (missing {missing[:3]}, unexpected {unexpected[:3]})")


class FrameEncoder(nn.Module):
    """One frame -> one d-dim token: normalize (contract mean/std), p_φ, linear projection."""

    def __init__(self, cfg: EncoderConfig, spec: InputSpec) -> None:
        super().__init__()
        spatial = cfg.pool != "avg"
        self.backbone, feat = make_backbone(cfg, spatial=spatial)
        # avg is folded into the backbone (the layout of every earlier checkpoint); grid/attn pool here.
        self.pool: nn.Module = SpatialPool(cfg.pool, feat, cfg.pool_grid, cfg.pool_heads) if spatial else nn.Identity()
        out = self.pool.out_dim if spatial else feat
        self.proj = nn.Linear(out, cfg.embed_dim)
        kaiming_init(self.proj)
        self.register_buffer("mean", torch.tensor(spec.mean, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(spec.std, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) float in [0, 1] -> (B, d)."""
        return self.proj(self.pool(self.backbone((x - self.mean) / self.std)))

    def forward_uint8(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) uint8 -> (B, d): the exported ``encoder.onnx`` graph."""
        x = frames.permute(0, 3, 1, 2).to(torch.float32) / 255.0  # (B, 3, H, W)
        return self.forward(x)


class HistoryEncoder(nn.Module):
    """TransformerEncoder over frame tokens with a learned context token -> the context output Z^i."""

    def __init__(self, cfg: EncoderConfig, n_tokens: int) -> None:
        super().__init__()
        d = cfg.embed_dim
        self.context = nn.Parameter(torch.zeros(1, 1, d))
        self.pos = nn.Parameter(torch.zeros(1, n_tokens + 1, d))
        nn.init.normal_(self.context, std=0.02)
        nn.init.normal_(self.pos, std=0.02)
        layer = nn.TransformerEncoderLayer(
            d, cfg.n_heads, cfg.ff_dim, cfg.dropout, batch_first=True, norm_first=True, activation="gelu"
        )
        # enable_nested_tensor=False keeps the graph exportable (no fast-path branch).
        self.transformer = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        self.n_tokens = n_tokens

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, T, d) -> (B, d)."""
        b, t, _ = tokens.shape
        if t != self.n_tokens:
            raise ValueError(f"HistoryEncoder built for {self.n_tokens} tokens, got {t}")
        x = torch.cat([self.context.expand(b, -1, -1), tokens], dim=1) + self.pos  # (B, T+1, d)
        return self.norm(self.transformer(x)[:, 0])


def mlp(dims: list[int], final_act: bool = False) -> nn.Sequential:
    """Linear-ReLU stack; used for projectors, the goal encoder and the head."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(dims) - 2 or final_act:
            layers.append(nn.ReLU(inplace=True))
    seq = nn.Sequential(*layers)
    kaiming_init(seq)
    return seq


def goal_features(goal: torch.Tensor, scale: float = 10.0) -> torch.Tensor:
    """(B, 2) polar (distance m, bearing rad) -> (B, 3) (distance / scale, cos, sin): smooth in bearing."""
    return torch.stack([goal[:, 0] / scale, torch.cos(goal[:, 1]), torch.sin(goal[:, 1])], dim=-1)


@dataclass
class PolicyConfig:
    """The downstream policy's sizes."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    n_frames: int = 6  # τP (1 for the single-frame variant)
    horizon: int = 20  # τF
    goal_dim: int = 64  # goal MLP output
    head_hidden: int = 256
    use_images: bool = True  # False = the goal-only baseline (no image path at all)
    # Seed of the trainable parts' initialization (each part from its own stream, see ``seeded``): the image
    # policies and the goal-only baseline built with one seed start from the same goal MLP and head weights
    # (goal-only's head keeps the goal columns of the image policy's first head layer).
    init_seed: int = 0
    # "unit": the (distance, bearing) pair is divided by its norm (+6e-6) before the goal MLP, inside the
    # graph, as the authors' code does (goal definition ``reference``); robots still send polar m / rad.
    goal_normalization: str = "none"
    # Trajectory hypotheses K: 1 = one regressed trajectory (the paper). K > 1: the head proposes K
    # trajectories and a score for each, trained winner-takes-all (:func:`multimodal_loss`), and the
    # graph answers with the best-scored one. Regression on one trajectory averages an expert that passes
    # an obstacle sometimes on the left and sometimes on the right into a path straight through it.
    modes: int = 1
    # The robot's own motion as an input: the odometry (v, ω) over each of the τP history frames' 4 Hz periods
    # (:func:`export.contract.odometry_velocity`; ``WindowIndex.attach_velocity``), normalized like the actions.
    # A robot pressed against something sees τP identical frames, as does one waiting for a pedestrian; its
    # wheels' velocity tells them apart (the privileged driver stops stalling with it, docs/drive.md).
    velocity_input: bool = False
    velocity_dim: int = 32  # velocity MLP output

    def __post_init__(self) -> None:
        if self.modes < 1:
            raise ValueError(f"modes must be >= 1, got {self.modes}")

    def to_json(self) -> dict[str, Any]:
        """Plain dict."""
        return asdict(self)


#: Multimodal head: the share of the regression loss spread over every hypothesis (relaxed
#: winner-takes-all, so no hypothesis is left untrained), and the weight of the hypothesis-score
#: cross-entropy next to the (normalized-action) MSE.
WTA_EPSILON = 0.05
MODE_SCORE_WEIGHT = 0.1


def step_weighted_mse(pred: torch.Tensor, target: torch.Tensor, step_weights: torch.Tensor | None = None) -> torch.Tensor:
    """(B, τF, 2) vs (B, τF, 2) -> mean squared error; ``step_weights`` (τF,) weighs each future step (mean 1)."""
    if step_weights is None:
        return nn.functional.mse_loss(pred, target)
    return ((pred - target).pow(2) * step_weights[None, :, None]).mean()


def halflife_weights(n_future: int, halflife: float | None) -> torch.Tensor | None:
    """(τF,) weights 0.5 ** (t / halflife) scaled to mean 1, or None (uniform) for no half-life."""
    if halflife is None:
        return None
    w = 0.5 ** (torch.arange(n_future, dtype=torch.float64) / float(halflife))
    return (w * (n_future / w.sum())).float()


def multimodal_loss(trajs: torch.Tensor, logits: torch.Tensor, target: torch.Tensor,
                    step_weights: torch.Tensor | None = None) -> torch.Tensor:
    """(B, K, τF, 2) hypotheses + (B, K) scores vs (B, τF, 2) target -> relaxed winner-takes-all loss.

    The hypothesis closest to the target (per-sample MSE, each step weighted by ``step_weights`` when given)
    takes most of the regression gradient, and the scores learn, by cross-entropy, which hypothesis that was.
    """
    sq = (trajs - target[:, None]).pow(2)  # (B, K, τF, 2)
    if step_weights is not None:
        sq = sq * step_weights[None, None, :, None]
    err = sq.mean(dim=(2, 3))  # (B, K)
    best = err.detach().argmin(dim=1)  # (B,)
    reg = (1.0 - WTA_EPSILON) * err.gather(1, best[:, None]).mean() + WTA_EPSILON * err.mean()
    return reg + MODE_SCORE_WEIGHT * nn.functional.cross_entropy(logits, best)


class PolicyModel(nn.Module):
    """History frames + polar goal -> (B, τF, 2) normalized actions; ``encode``/``decode`` are the streaming pair."""

    def __init__(self, cfg: PolicyConfig, spec: InputSpec) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.encoder.embed_dim
        self.use_images = cfg.use_images
        s = cfg.init_seed
        if cfg.use_images:
            self.frame_encoder = seeded(s, 1, lambda: FrameEncoder(cfg.encoder, spec))
            self.history = seeded(s, 2, lambda: HistoryEncoder(cfg.encoder, cfg.n_frames))
            seeded(s, 3, lambda: kaiming_transformer(self.history.transformer))
        goal_in = 2 if cfg.goal_normalization == "unit" else 3
        self.goal_mlp = seeded(s, 4, lambda: mlp([goal_in, cfg.goal_dim, cfg.goal_dim], final_act=True))
        vel_dim = cfg.velocity_dim if cfg.velocity_input else 0
        if cfg.velocity_input:  # (τP · 2) normalized (v, ω) -> velocity_dim
            self.velocity_mlp = seeded(s, 6, lambda: mlp([cfg.n_frames * 2, vel_dim, vel_dim], final_act=True))
        # K > 1: K trajectories (K * τF * 2) then K scores
        n_out = cfg.horizon * 2 if cfg.modes == 1 else cfg.modes * (cfg.horizon * 2 + 1)
        head = seeded(s, 5, lambda: mlp([d + cfg.goal_dim + vel_dim, cfg.head_hidden, cfg.head_hidden, n_out]))
        if not cfg.use_images:  # the same head minus the image columns: identical weights on the goal inputs
            first = nn.Linear(cfg.goal_dim + vel_dim, cfg.head_hidden)
            with torch.no_grad():
                first.weight.copy_(head[0].weight[:, d:])
                first.bias.copy_(head[0].bias)
            head[0] = first
        self.head = head

    def encode(self, frames_uint8: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) uint8 -> (B, d) per-frame embeddings (``encoder.onnx``)."""
        return self.frame_encoder.forward_uint8(frames_uint8)

    def _head_out(self, embeddings: torch.Tensor, goal: torch.Tensor, velocity: torch.Tensor | None) -> torch.Tensor:
        if self.cfg.goal_normalization == "unit":  # the authors' unit (r, θ) vector; in the exported graph too
            g = self.goal_mlp(goal / (torch.linalg.vector_norm(goal, dim=-1, keepdim=True) + 6e-6))
        else:
            g = self.goal_mlp(goal_features(goal))
        parts = [self.history(embeddings), g] if self.use_images else [g]
        if self.cfg.velocity_input:
            if velocity is None:
                raise ValueError("this policy takes the robot's velocity (velocity_input): pass (B, τP, 2)")
            parts.append(self.velocity_mlp(velocity[:, -self.cfg.n_frames :].flatten(1)))  # (B, τP, 2) -> (B, 2τP)
        return self.head(torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0])

    def decode_modes(self, embeddings: torch.Tensor, goal: torch.Tensor,
                     velocity: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Every hypothesis: (B, K, τF, 2) normalized actions and (B, K) scores (K = ``cfg.modes``; K = 1: scores 0)."""
        out = self._head_out(embeddings, goal, velocity)
        k, n = self.cfg.modes, self.cfg.horizon * 2
        if k == 1:
            return out.view(-1, 1, self.cfg.horizon, 2), out.new_zeros((out.shape[0], 1))
        return out[:, : k * n].reshape(-1, k, self.cfg.horizon, 2), out[:, k * n :]  # (B, K, τF, 2), (B, K)

    def decode(self, embeddings: torch.Tensor, goal: torch.Tensor, velocity: torch.Tensor | None = None) -> torch.Tensor:
        """(B, τP, d) embeddings + (B, 2) goal [+ (B, τP, 2) normalized velocity] -> (B, τF, 2) normalized
        actions (``head.onnx``): the best-scored hypothesis when ``cfg.modes`` > 1."""
        if self.cfg.modes == 1:
            return self._head_out(embeddings, goal, velocity).view(-1, self.cfg.horizon, 2)  # (B, τF, 2)
        trajs, scores = self.decode_modes(embeddings, goal, velocity)
        best = scores.argmax(dim=1)[:, None, None, None].expand(-1, 1, self.cfg.horizon, 2)  # (B, 1, τF, 2)
        return torch.gather(trajs, 1, best).squeeze(1)  # (B, τF, 2)

    def forward(self, frames_uint8: torch.Tensor, goal: torch.Tensor, velocity: torch.Tensor | None = None) -> torch.Tensor:
        """(B, τP, H, W, 3) uint8 + (B, 2) [+ (B, τP, 2)] -> (B, τF, 2) (``policy.onnx``)."""
        b, t = frames_uint8.shape[:2]
        if not self.use_images:
            return self.decode(frames_uint8.new_zeros((b, t, 0), dtype=torch.float32), goal, velocity)
        emb = self.encode(frames_uint8.reshape(b * t, *frames_uint8.shape[2:]))  # (B*τP, d)
        return self.decode(emb.view(b, t, -1), goal, velocity)  # (B, τP, d) -> (B, τF, 2)

    def embed_float(self, frames: torch.Tensor) -> torch.Tensor:
        """Training path: (B, τP, 3, H, W) float in [0, 1] -> (B, τP, d) frame embeddings ((B, τP, 0) without images)."""
        b, t = frames.shape[:2]
        if not self.use_images:
            return frames.new_zeros((b, t, 0))
        return self.frame_encoder(frames.flatten(0, 1)).view(b, t, -1)  # (B*τP, 3, H, W) -> (B, τP, d)


def count_parameters(module: nn.Module) -> int:
    """Trainable parameter count."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def sinusoid_positions(n: int, d: int) -> torch.Tensor:
    """(n, d) fixed sinusoidal positional encoding (for the action Transformer, if wanted)."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-math.log(10000.0) / d))
    pe = torch.zeros(n, d)
    pe[:, 0::2] = torch.sin(pos * div)
    pe[:, 1::2] = torch.cos(pos * div)[:, : pe[:, 1::2].shape[1]]
    return pe
