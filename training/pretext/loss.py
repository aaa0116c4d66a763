"""VICReg and the VANP objective, written like the equations.

VICReg(Z¹, Z²) = μ1 s(Z¹, Z²) + μ2 [v(Z¹) + v(Z²)] + μ3 [c(Z¹) + c(Z²)]   (Bardes et al. 2022)

- s: mean squared difference per sample and dimension. (The VICReg paper writes a sum over the d
  dimensions; its code — for which μ = 25, 25, 1 were tuned — takes the mean. We follow the code.)
- v(Z) = 1/d Σ_j max(0, γ − sqrt(Var(z_j) + ε)), unbiased variance over the batch.
- c(Z) = 1/d Σ_{i≠j} C(Z)_ij², C the (unbiased) covariance over the batch.
  The two v and two c terms are *summed*, as in the VANP paper's equation (VICReg's code halves them).

BarlowTwins(Z¹, Z²) = Σ_i (1 − C_ii)² + λ_offdiag Σ_{i≠j} C_ij²   (Zbontar et al. 2021), C the (d, d)
cross-correlation of the batch-standardized embeddings (biased batch std, as BatchNorm without affine
in the reference code): C = Ẑ¹ᵀ Ẑ² / B. The paper compares it with VICReg (``loss.objective``).

L_VANP = λ J(Z^i, Z^g) + (1 − λ) J(Z^i, Z^a), J = VICReg or BarlowTwins. A branch with weight 0 is skipped entirely.
All statistics are over the batch given; under DDP the caller gathers the embeddings of all ranks
first (:func:`training.pretext.distributed.gather_with_grad`). Computed in float32 whatever the autocast.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from training.pretext.config import LossConfig


def off_diagonal(m: torch.Tensor) -> torch.Tensor:
    """Off-diagonal entries of a square (d, d) matrix, flattened to (d*d - d,)."""
    d = m.shape[0]
    return m.flatten()[:-1].view(d - 1, d + 1)[:, 1:].flatten()


def variance_term(z: torch.Tensor, gamma: float = 1.0, eps: float = 1e-4) -> torch.Tensor:
    """v(Z): hinge on the per-dimension standard deviation."""
    std = torch.sqrt(z.var(dim=0) + eps)  # (d,) unbiased
    return F.relu(gamma - std).mean()


def covariance_term(z: torch.Tensor) -> torch.Tensor:
    """c(Z): squared off-diagonal covariances, divided by d."""
    n, d = z.shape
    zc = z - z.mean(dim=0)
    cov = (zc.T @ zc) / (n - 1)  # (d, d)
    return off_diagonal(cov).pow(2).sum() / d


def vicreg(z1: torch.Tensor, z2: torch.Tensor, cfg: LossConfig) -> dict[str, torch.Tensor]:
    """VICReg on (B, d) embeddings -> {"loss", "inv", "var", "cov"} (unweighted terms + weighted total)."""
    if z1.shape != z2.shape or z1.ndim != 2 or z1.shape[0] < 2:
        raise ValueError(
            f"vicreg needs two (B >= 2, d) embeddings of one shape, got {tuple(z1.shape)}, {tuple(z2.shape)}"
        )
    z1, z2 = z1.float(), z2.float()
    inv = F.mse_loss(z1, z2)
    var = variance_term(z1, cfg.gamma, cfg.eps) + variance_term(z2, cfg.gamma, cfg.eps)
    cov = covariance_term(z1) + covariance_term(z2)
    loss = cfg.sim * inv + cfg.var * var + cfg.cov * cov
    return {"loss": loss, "inv": inv, "var": var, "cov": cov}


def barlow_twins(z1: torch.Tensor, z2: torch.Tensor, cfg: LossConfig) -> dict[str, torch.Tensor]:
    """BarlowTwins on (B, d) embeddings -> {"loss", "on_diag", "off_diag"} (unweighted terms + weighted total)."""
    if z1.shape != z2.shape or z1.ndim != 2 or z1.shape[0] < 2:
        raise ValueError(
            f"barlow_twins needs two (B >= 2, d) embeddings of one shape, got {tuple(z1.shape)}, {tuple(z2.shape)}"
        )
    z1, z2 = z1.float(), z2.float()
    n = z1.shape[0]

    def standardize(z: torch.Tensor) -> torch.Tensor:
        return (z - z.mean(dim=0)) / torch.sqrt(z.var(dim=0, unbiased=False) + cfg.bt_eps)

    c = standardize(z1).T @ standardize(z2) / n  # (d, d) cross-correlation
    on = (torch.diagonal(c) - 1.0).pow(2).sum()
    off = off_diagonal(c).pow(2).sum()
    return {"loss": on + cfg.lambda_offdiag * off, "on_diag": on, "off_diag": off}


def objective(z1: torch.Tensor, z2: torch.Tensor, cfg: LossConfig) -> dict[str, torch.Tensor]:
    """The configured J(Z¹, Z²): :func:`vicreg` or :func:`barlow_twins` (``loss.objective``)."""
    return barlow_twins(z1, z2, cfg) if cfg.objective == "barlowtwins" else vicreg(z1, z2, cfg)


def mean_correlation(z1: torch.Tensor, z2: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Mean over dimensions of the Pearson correlation between z1_j and z2_j across the batch ((B, d) each).

    What the history embedding has learned to predict of its target, free of scale: 0 for unrelated embeddings,
    1 for equal ones. It also fixes where VICReg's invariance and variance terms balance: with both embeddings at
    std s < γ = 1 per dimension and correlation ρ, s's part of the loss is μ1 · 2 s² (1 − ρ) + μ2 · 2 (1 − s),
    lowest at s = μ2 / (2 μ1 (1 − ρ)): with μ1 = μ2 (25, 25), s = 1 / (2 (1 − ρ)), below 1 unless ρ ≥ 0.5
    (docs/training.md, "Why the std stays below 1").
    """
    a = z1.detach().float() - z1.detach().float().mean(dim=0)
    b = z2.detach().float() - z2.detach().float().mean(dim=0)
    return ((a * b).sum(dim=0) / (a.norm(dim=0) * b.norm(dim=0) + eps)).mean()


def vanp_loss(
    z_image: torch.Tensor, z_goal: torch.Tensor | None, z_action: torch.Tensor | None, cfg: LossConfig
) -> dict[str, torch.Tensor]:
    """λ·J(Z^i, Z^g) + (1−λ)·J(Z^i, Z^a) -> {"loss", "goal/*", "action/*", "std/<branch>", "corr/<target>"}
    (J: ``loss.objective``).

    ``std/*`` is the mean per-dimension standard deviation of each (projected) embedding: ~0 = collapse.
    ``corr/goal`` and ``corr/action`` are :func:`mean_correlation` of Z^i with that target.
    """
    out: dict[str, torch.Tensor] = {}
    total = z_image.new_zeros((), dtype=torch.float32)
    out["std/image"] = z_image.detach().float().std(dim=0).mean()
    for name, z, weight in (("goal", z_goal, cfg.lam), ("action", z_action, 1.0 - cfg.lam)):
        if weight == 0.0:
            continue
        if z is None:
            raise ValueError(
                f"loss weight of the {name} term is {weight} but the model produced no {name} embedding"
            )
        terms = objective(z_image, z, cfg)
        total = total + weight * terms["loss"]
        out.update({f"{name}/{k}": v for k, v in terms.items()})
        out[f"std/{name}"] = z.detach().float().std(dim=0).mean()
        out[f"corr/{name}"] = mean_correlation(z_image, z)
    out["loss"] = total
    return out


def effective_rank(z: torch.Tensor) -> torch.Tensor:
    """Effective rank of a (N, d) embedding matrix (Roy & Vetterli 2007): exp of the entropy of its singular values.

    The rows are centred first; with p_k = σ_k / Σ σ, erank = exp(−Σ p_k log p_k), between 1 (every sample on
    one line: dimensional collapse) and min(N, d) (all directions used equally).
    """
    z = z.detach().float()
    z = z - z.mean(dim=0)
    s = torch.linalg.svdvals(z)
    p = s / s.sum().clamp_min(1e-12)
    p = p[p > 0]
    return torch.exp(-(p * p.log()).sum())


def embedding_stats(z: torch.Tensor, prefix: str) -> dict[str, torch.Tensor]:
    """Collapse monitors of (N, d) embeddings: mean and min per-dimension std, and the effective rank."""
    z = z.detach().float()
    std = z.std(dim=0)  # (d,)
    return {f"{prefix}/std_mean": std.mean(), f"{prefix}/std_min": std.min(), f"{prefix}/erank": effective_rank(z)}
