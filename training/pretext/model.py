"""The VANP pretext model: history frames, future actions and the goal image -> three embeddings.

- p_φ (:class:`~training.models.FrameEncoder`) turns every history frame *and* the goal image into a
  d-dim token in ONE batched pass (so BatchNorm sees them together and the goal shares p_φ).
- The image Transformer (:class:`~training.models.HistoryEncoder`, context token + learned positions)
  turns the τP frame tokens into Z^i. GoalIn appends the goal token to its input instead.
- f_ξ (:class:`ActionEncoder`) embeds each future (v, ω) linearly, adds positions and its own context
  token and runs a TransformerEncoder -> Z^a.
- Z^g is the goal token itself (GoalOut).
- Three-layer MLP projectors (expanders) map each embedding to the VICReg space (1024-d).

Attribute names ``frame_encoder`` and ``history`` match :class:`~training.models.PolicyModel`, so the
pretext state dict restricted to those prefixes loads into a policy unchanged.
Kaiming-normal initialization throughout (convs and linears), as the paper states.
"""

from __future__ import annotations

import torch
from torch import nn

from export.contract import InputSpec
from training.models import EncoderConfig, FrameEncoder, HistoryEncoder, kaiming_init, kaiming_transformer
from training.pretext.config import ActionEncoderConfig, PretextModelConfig

ENCODER_PREFIXES = ("frame_encoder.", "history.")


def projector(in_dim: int, dims: tuple[int, ...], bn: bool = True) -> nn.Sequential:
    """VICReg expander: (Linear, BN, ReLU) x (n-1), then Linear; Kaiming-normal weights."""
    layers: list[nn.Module] = []
    widths = [in_dim, *dims]
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
        last = i == len(widths) - 2
        layers.append(nn.Linear(a, b, bias=last or not bn))
        if not last:
            if bn:
                layers.append(nn.BatchNorm1d(b))
            layers.append(nn.ReLU(inplace=True))
    seq = nn.Sequential(*layers)
    kaiming_init(seq)
    return seq


class ActionEncoder(nn.Module):
    """f_ξ: (B, τF, 2) normalized actions -> (B, d) Z^a via a context-token TransformerEncoder."""

    def __init__(self, cfg: ActionEncoderConfig, horizon: int, out_dim: int) -> None:
        super().__init__()
        self.embed = nn.Linear(2, cfg.width)  # per step (v, ω) -> token
        # The image Transformer's class does exactly what f_ξ needs: context token + learned positions.
        tcfg = EncoderConfig(
            backbone="small",  # unused: only the Transformer sizes are read
            embed_dim=cfg.width,
            n_layers=cfg.n_layers,
            n_heads=cfg.n_heads,
            ff_dim=cfg.ff_dim,
            dropout=cfg.dropout,
        )
        self.transformer = HistoryEncoder(tcfg, horizon)
        self.out = nn.Linear(cfg.width, out_dim) if cfg.width != out_dim else nn.Identity()
        kaiming_init(self.embed)
        kaiming_init(self.out)

    def forward(self, actions: torch.Tensor) -> torch.Tensor:
        """(B, τF, 2) -> (B, d)."""
        return self.out(self.transformer(self.embed(actions)))  # (B, τF, w) -> (B, w) -> (B, d)


class PretextModel(nn.Module):
    """VANP's vision-action model; ``use_goal``/``use_action`` follow λ (a weight-0 branch is not built)."""

    def __init__(
        self, cfg: PretextModelConfig, spec: InputSpec, horizon: int, use_goal: bool, use_action: bool,
        range_columns: int = 0,
    ) -> None:
        super().__init__()
        if not (use_goal or use_action):
            raise ValueError("at least one of the goal and action branches is needed")
        self.cfg = cfg
        self.n_frames = spec.n_frames
        self.goal_in = cfg.goal_mode == "in"
        self.use_goal, self.use_action = use_goal, use_action
        d = cfg.encoder.embed_dim
        self.frame_encoder = FrameEncoder(cfg.encoder, spec)
        self.history = HistoryEncoder(cfg.encoder, spec.n_frames + (1 if self.goal_in else 0))
        self.action_encoder = ActionEncoder(cfg.action, horizon, d) if use_action else None
        # The paper initializes *all* deep networks Kaiming-normal: the Transformers too (PyTorch's default
        # there is Xavier / Kaiming-uniform). The backbone, the 512-d maps and the projectors already are.
        kaiming_transformer(self.history)
        if self.action_encoder is not None:
            kaiming_transformer(self.action_encoder.transformer)
        self.proj_image = projector(d, cfg.projector, cfg.projector_bn)
        if cfg.shared_projector:
            self.proj_goal = self.proj_action = None  # the image projector serves every branch
        else:
            self.proj_goal = projector(d, cfg.projector, cfg.projector_bn) if use_goal else None
            self.proj_action = projector(d, cfg.projector, cfg.projector_bn) if use_action else None
        # The auxiliary range head (loss.range_weight > 0): a linear read-out of every frame embedding, so the
        # range profile must be in the embedding the policy inherits. Not part of the exported encoder.
        self.range_head = nn.Linear(d, range_columns) if range_columns > 0 else None

    def _project(self, head: nn.Module | None, z: torch.Tensor) -> torch.Tensor:
        return (head if head is not None else self.proj_image)(z)

    def forward(
        self, frames: torch.Tensor, goal_image: torch.Tensor | None, actions: torch.Tensor | None
    ) -> dict[str, torch.Tensor]:
        """frames (B, τP, 3, H, W) float [0, 1], goal_image (B, 3, H, W), actions (B, τF, 2) -> embeddings.

        Returns ``image`` Z'^i, ``goal`` Z'^g, ``action`` Z'^a (projected, (B, P); a branch switched off by λ
        is absent), ``repr_image`` Z^i (B, d), the un-projected representation, and ``frame_tokens`` (B, τP, d),
        p_φ's per-frame embeddings (detached), both for collapse monitoring; with a range head, ``ranges``
        (B, τP, K), each frame's predicted range profile.
        A plain dict so DDP can find the output tensors.
        """
        b, t = frames.shape[:2]
        need_goal_image = self.goal_in or self.use_goal
        images = frames.flatten(0, 1)  # (B*τP, 3, H, W)
        if need_goal_image:
            if goal_image is None:
                raise ValueError("this model needs the goal image")
            images = torch.cat([images, goal_image], dim=0)  # (B*τP + B, 3, H, W)
        tokens = self.frame_encoder(images)  # (B*τP [+ B], d)
        frame_tokens = tokens[: b * t].view(b, t, -1)  # (B, τP, d)
        goal_token = tokens[b * t :] if need_goal_image else None  # (B, d)
        if self.goal_in:
            assert goal_token is not None
            seq = torch.cat([frame_tokens, goal_token[:, None]], dim=1)  # (B, τP+1, d): goal token last
            z_i = self.history(seq)  # (B, d)
        else:
            z_i = self.history(frame_tokens)  # (B, d)
        out = {"image": self.proj_image(z_i), "repr_image": z_i, "frame_tokens": frame_tokens.detach()}
        if self.range_head is not None:
            out["ranges"] = self.range_head(frame_tokens)  # (B, τP, K) range profile per history frame
        if self.use_goal:
            assert goal_token is not None
            out["goal"] = self._project(self.proj_goal, goal_token)
        if self.use_action:
            if actions is None:
                raise ValueError("this model needs the future actions")
            assert self.action_encoder is not None
            out["action"] = self._project(self.proj_action, self.action_encoder(actions))
        return out

    def encoder_state(self) -> dict[str, torch.Tensor]:
        """The policy-compatible part of the state dict: ``frame_encoder.*`` and ``history.*``.

        Under GoalIn the image Transformer has one more position (the goal token, last); the policy has
        none, so the positional table is cut to the context token + τP frames.
        """
        state = {k: v for k, v in self.state_dict().items() if k.startswith(ENCODER_PREFIXES)}
        if self.goal_in:
            state["history.pos"] = state["history.pos"][:, : self.n_frames + 1].clone()  # (1, τP+1, d)
        return state
