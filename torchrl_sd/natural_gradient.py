"""The pieces of TRPO's natural-gradient step (the paper's eq. ``obj_trpo``), as small pure functions."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch


def conjugate_gradient(
    matvec: Callable[[torch.Tensor], torch.Tensor],
    b: torch.Tensor,
    *,
    iterations: int = 10,
    residual_tol: float = 1e-10,
) -> torch.Tensor:
    """Approximately solve ``A x = b`` for a symmetric positive-definite ``A`` given as ``matvec``.

    The classic conjugate-gradient iteration, as in OpenAI baselines' ``cg``: at most
    ``iterations`` products with ``A``, stopping early once ``r.r < residual_tol``.

    Args:
        matvec: ``v -> A v``.
        b: the right-hand side.
        iterations: the maximum number of iterations.
        residual_tol: the squared-residual tolerance.

    Examples:
        >>> import torch
        >>> A = torch.tensor([[4.0, 1.0], [1.0, 3.0]])
        >>> x = conjugate_gradient(lambda v: A @ v, torch.tensor([1.0, 2.0]))
        >>> torch.allclose(A @ x, torch.tensor([1.0, 2.0]))
        True
    """
    x = torch.zeros_like(b)
    residual = b.clone()
    direction = b.clone()
    residual_sq = residual @ residual
    for _ in range(iterations):
        if residual_sq < residual_tol:
            break
        a_direction = matvec(direction)
        step = residual_sq / (direction @ a_direction)
        x = x + step * direction
        residual = residual - step * a_direction
        new_residual_sq = residual @ residual
        direction = residual + (new_residual_sq / residual_sq) * direction
        residual_sq = new_residual_sq
    return x


def trust_region_step(
    direction: torch.Tensor, fisher_direction: torch.Tensor, max_kl: float
) -> torch.Tensor:
    """Scale a search direction ``x`` to the KL radius: ``s = x * sqrt(2 * max_kl / x.F.x)``.

    Examples:
        >>> import torch
        >>> x = torch.tensor([1.0, 0.0])
        >>> trust_region_step(x, 2 * x, max_kl=0.01)  # x.F.x = 2
        tensor([0.1000, 0.0000])
    """
    curvature = (direction @ fisher_direction).clamp_min(torch.finfo(direction.dtype).tiny)
    return direction * torch.sqrt(2 * max_kl / curvature)


def flat_grad(
    output: torch.Tensor,
    params: Sequence[torch.Tensor],
    *,
    create_graph: bool = False,
    retain_graph: bool | None = None,
) -> torch.Tensor:
    """The gradient of a scalar ``output`` with respect to ``params``, flattened into one vector.

    Parameters that ``output`` does not depend on get a zero gradient.
    """
    grads = torch.autograd.grad(
        output, params, create_graph=create_graph, retain_graph=retain_graph, allow_unused=True
    )
    return torch.cat(
        [
            (torch.zeros_like(p) if g is None else g).reshape(-1)
            for g, p in zip(grads, params, strict=True)
        ]
    )


def flat_parameters(params: Sequence[torch.Tensor]) -> torch.Tensor:
    """A detached copy of ``params`` flattened into one vector."""
    return torch.cat([p.detach().reshape(-1) for p in params])


@torch.no_grad()
def assign_flat_parameters(params: Sequence[torch.Tensor], flat: torch.Tensor) -> None:
    """Write the vector ``flat`` back into ``params``, in place."""
    offset = 0
    for p in params:
        p.copy_(flat[offset : offset + p.numel()].view_as(p))
        offset += p.numel()
    if offset != flat.numel():
        raise ValueError(f"flat has {flat.numel()} entries but the parameters hold {offset}.")
