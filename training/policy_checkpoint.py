"""The downstream policy checkpoint: everything export needs to rebuild the PolicyModel and its contract.

``config["policy"]`` is a :class:`~training.models.PolicyConfig` as a dict; ``contract`` is the
contract the policy was trained under (geometry, τP, τF, rate, action min/max, IO names, E).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from export.contract import Contract, InputSpec
from training.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from training.errors import UserError
from training.models import EncoderConfig, PolicyConfig, PolicyModel

POLICY_KIND = "policy"


def policy_config_from_dict(d: dict[str, Any]) -> PolicyConfig:
    """Inverse of ``PolicyConfig.to_json()``; unknown keys are a clear error."""
    d = dict(d)
    enc = EncoderConfig(**d.pop("encoder", {}))
    try:
        return PolicyConfig(encoder=enc, **d)
    except (TypeError, ValueError) as exc:
        raise UserError(f"policy config: {exc}") from None


def policy_contract(cfg: PolicyConfig, base: Contract) -> Contract:
    """The contract a policy serves under: the dataset's limits and geometry plus the policy's sizes."""
    from dataclasses import replace

    contract = replace(
        base,
        input=replace(base.input, n_frames=cfg.n_frames),
        actions=replace(base.actions, horizon=cfg.horizon),
        io=replace(base.io, embed_dim=cfg.encoder.embed_dim if cfg.use_images else 0),
    )
    return contract.with_velocity() if cfg.velocity_input else contract


def save_policy(
    path: Path | str,
    model: PolicyModel,
    contract: Contract,
    *,
    config: dict[str, Any] | None = None,
    metrics: dict[str, Any] | None = None,
    provenance: dict[str, Any] | None = None,
) -> Path:
    """Write a policy checkpoint (config["policy"] = the model's PolicyConfig)."""
    cfg = dict(config or {})
    cfg["policy"] = model.cfg.to_json()
    return save_checkpoint(
        path,
        Checkpoint(
            kind=POLICY_KIND,
            state=model.state_dict(),
            config=cfg,
            contract=contract.to_dict(),
            metrics=metrics or {},
            provenance=provenance or {},
        ),
    )


def load_policy(path: Path | str) -> tuple[PolicyModel, Contract, Checkpoint]:
    """Rebuild a PolicyModel (eval mode) and its contract from a policy checkpoint."""
    ckpt = load_checkpoint(path, kind=POLICY_KIND)
    if "policy" not in ckpt.config:
        raise UserError(f"policy checkpoint {path} has no config['policy']")
    cfg = policy_config_from_dict(ckpt.config["policy"])
    contract = ckpt.contract_obj()
    if cfg.velocity_input and not contract.takes_velocity:  # saved before the contract named the input
        contract = contract.with_velocity()
    spec: InputSpec = contract.input
    model = PolicyModel(cfg, spec)
    missing, unexpected = model.load_state_dict(ckpt.state, strict=False)
    if missing or unexpected:
        raise UserError(
            f"policy checkpoint {path} does not match its config (missing {missing[:3]}, unexpected {unexpected[:3]})"
        )
    return model.eval(), contract, ckpt
