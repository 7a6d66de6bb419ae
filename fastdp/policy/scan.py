"""Selective scan (Mamba's S6 recurrence) in plain PyTorch; mamba_ssm's CUDA kernel when present.

For every channel d and state n (all tensors per batch row):

    h_t = exp(delta_t A) * h_{t-1} + delta_t B_t u_t        h_0 = 0
    y_t = <C_t, h_t> + D u_t,        out_t = y_t * silu(z_t)

with delta = softplus(delta + delta_bias) when asked (mamba_ssm.selective_scan_ref's semantics).

The recurrence runs over time, one fused multiply-add per token (`linear_recurrence`, the one
implementation; fastdp/deploy/ops/fastdp_ops.c has the C form, tested against it): our
sequences are 8-32 tokens, where this beats a closed form with an (L, L) mask by 7-100x on CPU
(docs/policy.md). The states are kept (b, l, n, d), channels last, the layout the ONNX export
traces as well. Training goes through `_Recurrence`, whose backward is written by hand, or, where
a C compiler is at hand, through the C form of forward and backward (fastdp/policy/scan_kernel.py,
tested against this one), which keeps the states in cache instead of ~12 passes over them.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from fastdp.policy import scan_kernel

try:  # the fused CUDA kernel, only when mamba_ssm is installed with its extension
    from mamba_ssm.ops.selective_scan_interface import selective_scan_fn as _cuda_selective_scan
except Exception:  # noqa: BLE001 - ImportError, or a broken build raising at import
    _cuda_selective_scan = None

SCAN_METHODS = ("loop",)  # plain-PyTorch formulations; "cuda" is mamba_ssm's kernel


def linear_recurrence(a: torch.Tensor, b: torch.Tensor, inplace: bool = False) -> torch.Tensor:
    """h_t = a_t * h_{t-1} + b_t along dim 1 with h_0 = b_0: a, b (bt, l, ...) -> h (bt, l, ...).

    inplace: the states overwrite b (one op per token, no copies: the eager path); else each
    token's state is a new tensor, joined at the end (what autograd-free ONNX tracing needs).
    """
    decay, drive = a.split(1, dim=1), b.split(1, dim=1)  # l x (bt, 1, ...)
    update = torch.Tensor.addcmul_ if inplace else torch.addcmul
    states = [drive[0]]
    for t in range(1, len(drive)):
        states.append(update(drive[t], decay[t], states[-1]))
    return b if inplace else torch.cat(states, dim=1)


class _Recurrence(torch.autograd.Function):
    """y_t = <C_t, h_t> with h_t = a_t * h_{t-1} + b_t, and a hand-written reverse-time backward.

    Autograd through the token loop records 2 ops per token and keeps every slice; this keeps
    one (bt, l, n, d) state buffer and runs the adjoint recurrence G_t = C_t gy_t + a_{t+1} G_{t+1}
    in place, which made the training step's scan several times faster on CPU (docs/policy.md).
    """

    @staticmethod
    def forward(ctx, a: torch.Tensor, b: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
        # a, b (bt, l, n, d); C (bt, l, n) -> y (bt, l, d)
        h = linear_recurrence(a, b.clone(), inplace=True)
        ctx.save_for_backward(a, h, C)
        return (C.unsqueeze(2) @ h).squeeze(2)

    @staticmethod
    def backward(ctx, gy: torch.Tensor):
        a, h, C = ctx.saved_tensors
        gy = gy.contiguous()
        grad_C = (h @ gy.unsqueeze(-1)).squeeze(-1)  # (bt, l, n, d) @ (bt, l, d, 1) -> (bt, l, n)
        G = C.unsqueeze(-1) * gy.unsqueeze(-2)  # dL/dh_t from y_t alone: (bt, l, n, d)
        adjoint, decay = G.unbind(1), a.unbind(1)
        for t in range(len(adjoint) - 2, -1, -1):
            adjoint[t].addcmul_(decay[t + 1], adjoint[t + 1])
        grad_a = torch.zeros_like(a)
        torch.mul(G[:, 1:], h[:, :-1], out=grad_a[:, 1:])  # h_{-1} = 0, so grad_a_0 = 0
        return grad_a, G, grad_C


def _scan_loop(decay: torch.Tensor, drive: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
    """decay, drive (b, l, n, d); C (b, l, n) -> y (b, l, d)."""
    if torch.is_grad_enabled() and (decay.requires_grad or drive.requires_grad or C.requires_grad):
        return _Recurrence.apply(decay, drive, C)
    # drive is the caller's temporary: the states may overwrite it, except in an ONNX trace
    states = linear_recurrence(decay, drive, inplace=not torch.jit.is_tracing())  # (b, l, n, d)
    return (C.unsqueeze(2) @ states).squeeze(2)  # (b, l, 1, n) @ (b, l, n, d) -> (b, l, d)


def selective_scan_tokens(
    u: torch.Tensor,
    delta: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    D: torch.Tensor | None = None,
    z: torch.Tensor | None = None,
    delta_bias: torch.Tensor | None = None,
    delta_softplus: bool = False,
    method: str | None = None,
) -> torch.Tensor:
    """The scan in token-major layout: u, delta, z (b, l, d); A (d, n); B, C (b, l, n) -> (b, l, d).

    method: "loop" | "cuda" | None (None: the CUDA kernel for CUDA tensors when mamba_ssm is
    installed; on CPU when training, fastdp's C kernel where it builds; else "loop").
    """
    if method == "cuda" or (method is None and u.is_cuda and _cuda_selective_scan is not None):
        out = _cuda_selective_scan(
            u.transpose(1, 2), delta.transpose(1, 2), A, B.transpose(1, 2), C.transpose(1, 2),
            D, None if z is None else z.transpose(1, 2), delta_bias, delta_softplus,
        )  # fmt: skip
        return out.transpose(1, 2)
    if method not in (None, *SCAN_METHODS):
        raise ValueError(f"unknown scan method '{method}'; choose one of {SCAN_METHODS} or 'cuda'")
    if delta_bias is not None:
        delta = delta + delta_bias
    if delta_softplus:
        delta = F.softplus(delta)
    if method is None and scan_kernel.applies(u, delta, A, B, C):  # "loop": PyTorch's alone
        y = scan_kernel.KernelScan.apply(u, delta, A, B, C)
    else:
        y = _scan_torch(u, delta, A, B, C)
    if D is not None:
        y = torch.addcmul(y, u, D)
    if z is not None:
        y = y * F.silu(z)
    return y


def _scan_torch(u, delta, A, B, C) -> torch.Tensor:
    """y_t = <C_t, h_t>, h_t = exp(delta_t A) h_{t-1} + B_t delta_t u_t: (b, l, d), without D, z."""
    # A^T contiguous: autograd then sums A's gradient into a dense (n, d) tensor, ~3x faster
    decay = (delta.unsqueeze(2) * A.T.contiguous()).exp_()  # (b, l, 1, d) * (n, d) -> (b, l, n, d)
    drive = B.unsqueeze(-1) * (delta * u).unsqueeze(2)  # (b, l, n, 1) * (b, l, 1, d)
    return _scan_loop(decay, drive, C)


def selective_scan(
    u: torch.Tensor,
    delta: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    D: torch.Tensor | None = None,
    z: torch.Tensor | None = None,
    delta_bias: torch.Tensor | None = None,
    delta_softplus: bool = False,
    method: str | None = None,
) -> torch.Tensor:
    """mamba_ssm.selective_scan_fn's signature and layout: u, delta, z (b, d, l); A (d, n);
    B, C (b, n, l); D, delta_bias (d,) -> out (b, d, l)."""
    out = selective_scan_tokens(
        u.transpose(1, 2), delta.transpose(1, 2), A, B.transpose(1, 2), C.transpose(1, 2),
        D, None if z is None else z.transpose(1, 2), delta_bias, delta_softplus, method,
    )  # fmt: skip
    return out.transpose(1, 2)
