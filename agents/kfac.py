"""K-FAC: Kronecker-factored natural-gradient preconditioning of Linear layers (Martens & Grosse, 2015).

For a Linear layer with input a (with a 1 appended for the bias) and output
gradient g, the Fisher block E[vec(g aᵀ) vec(g aᵀ)ᵀ] is approximated by A ⊗ G
with A = E[a aᵀ] and G = E[g gᵀ]. The preconditioned gradient is
(A ⊗ G + λI)⁻¹ vec(∇W), computed exactly in the factors' eigenbases.
ACKTR (Wu et al., 2017) adds a trust region on the step's KL estimate.
"""

from __future__ import annotations

import torch
from torch import nn


class KFAC:
    """Running Kronecker factors for every nn.Linear of `module`, and the preconditioned step."""

    def __init__(self, module: nn.Module, lr: float = 0.25, damping: float = 1e-2, kl_clip: float = 1e-3,
                 stat_decay: float = 0.95) -> None:
        self.layers = [m for m in module.modules() if isinstance(m, nn.Linear)]
        self.lr, self.damping, self.kl_clip, self.stat_decay = lr, damping, kl_clip, stat_decay
        self.A = {m: None for m in self.layers}
        self.G = {m: None for m in self.layers}
        self._inputs: dict = {}
        self.collecting = False
        for m in self.layers:
            m.register_forward_hook(self._on_forward)

    def _on_forward(self, layer, inputs, output) -> None:
        a = inputs[0].detach()  # kept for the Fisher backward pass that may follow
        self._inputs[layer] = torch.cat([a, torch.ones(a.shape[0], 1)], dim=1)
        if output.requires_grad:
            output.register_hook(lambda grad, layer=layer: self._on_output_grad(layer, grad))

    def _on_output_grad(self, layer, grad: torch.Tensor) -> None:
        if not self.collecting:
            return
        a = self._inputs[layer]
        n = a.shape[0]
        g = grad.detach() * n  # per-sample output gradients (the loss is a batch mean)
        self._update(self.A, layer, a.T @ a / n)
        self._update(self.G, layer, g.T @ g / n)

    def _update(self, store: dict, layer, value: torch.Tensor) -> None:
        old = store[layer]
        store[layer] = value if old is None else self.stat_decay * old + (1 - self.stat_decay) * value

    def accumulate(self, fisher_loss: torch.Tensor, module: nn.Module) -> None:
        """Update the factors from a sampled-Fisher loss (its gradients are discarded)."""
        self.collecting = True
        module.zero_grad()
        fisher_loss.backward(retain_graph=True)
        self.collecting = False
        module.zero_grad()

    def precondition(self, layer: nn.Linear, grad: torch.Tensor) -> torch.Tensor:
        """(A ⊗ G + λI)⁻¹ vec(grad) for the layer's [W | b] gradient, returned in matrix form."""
        ea, qa = _eigh(self.A[layer])
        eg, qg = _eigh(self.G[layer])
        v = qg.T @ grad @ qa
        v = v / (eg[:, None] * ea[None, :] + self.damping)
        return qg @ v @ qa.T

    def step(self) -> float:
        """Replace each layer's gradient by its natural gradient, scaled by the trust region; returns the scale."""
        updates, vfv = [], 0.0
        for m in self.layers:
            if m.weight.grad is None or self.A[m] is None:
                continue
            grad = torch.cat([m.weight.grad, m.bias.grad[:, None]], dim=1)
            nat = self.precondition(m, grad)
            vfv += float((nat * grad).sum()) * self.lr ** 2
            updates.append((m, nat))
        scale = min(1.0, (2 * self.kl_clip / vfv) ** 0.5) if vfv > 0 else 1.0
        with torch.no_grad():
            for m, nat in updates:
                m.weight -= self.lr * scale * nat[:, :-1]
                m.bias -= self.lr * scale * nat[:, -1]
        return scale

    def state_dict(self) -> dict:
        return {"A": [self.A[m] for m in self.layers], "G": [self.G[m] for m in self.layers]}

    def load_state_dict(self, d: dict) -> None:
        for m, a, g in zip(self.layers, d["A"], d["G"]):
            self.A[m], self.G[m] = a, g


def _eigh(factor: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Eigen-decomposition of a Kronecker factor, robust to the near-singular ones training produces.

    In float64 on the symmetrised matrix; if LAPACK still fails to converge (it did once in a
    hard-mode run), again with a small diagonal jitter. The factors are PSD, so negative
    round-off eigenvalues are clamped to 0.
    """
    m = ((factor + factor.T) / 2).double()
    try:
        e, q = torch.linalg.eigh(m)
    except torch.linalg.LinAlgError:
        jitter = 1e-6 * float(m.diagonal().abs().mean()) + 1e-12
        e, q = torch.linalg.eigh(m + jitter * torch.eye(m.shape[0], dtype=m.dtype))
    return e.clamp_min(0.0).to(factor.dtype), q.to(factor.dtype)
