"""ONNX export: one traceable forward from observation history to the action chunk.

`ChunkGraph` composes the policy's own pieces (normalizer constants, DP3 encoder, prior encoder,
denoiser, DDIM step) into a forward with the fixed DDIM schedule unrolled, so the graph needs no
loop and no Python control flow. Two graphs per export (see docs/deployment.md):

    policy.onnx       cold start: point_cloud, agent_pos, noise          -> actions
    policy.warm.onnx  warm start: point_cloud, agent_pos, noise, prior   -> actions

For the mamba backbone the denoiser is re-expressed for a small, fast ONNX Runtime graph (the
numbers behind each choice are in docs/deployment.md); it computes the same function as
`FastDPBackbone.denoise`:

- FiLM for every (step, layer) comes out of one matmul per chunk: FiLM is linear in
  mish([step_embedding, cond]) = [mish(step_embedding), mish(cond)], and the step-embedding half is
  a constant for a fixed schedule;
- the depthwise causal conv over the 8-ish tokens is a masked (L, L, d_inner) band product;
- the selective scan runs token by token on (B, 1, d_state, d_inner) slices (contiguous in
  d_inner), which beat the closed-form (L x L) scan here by 10x: that one needs L x L x d_inner x
  d_state exponentials;
- softplus and mish are written with Exp/Log/Div, which onnxruntime vectorizes (its Softplus op
  is ~50x slower per element on this CPU).

The U-Net runs its own `prepare`/`denoise` (it is convolution bound), with the same mish.
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

import fastdp
from fastdp.errors import FastDPError
from fastdp.policy.mamba import causal_depthwise_conv
from fastdp.policy.scan import selective_scan_tokens

MIN_OPSET = 17  # LayerNormalization
INPUTS_COLD = ("point_cloud", "agent_pos", "noise")
INPUTS_WARM = (*INPUTS_COLD, "prior")
OUTPUT = "actions"
SOFTPLUS_LINEAR_ABOVE = 20.0  # as torch.nn.functional.softplus's threshold
MISH_SATURATES_ABOVE = 20.0  # tanh(softplus(x)) == 1 in float32 beyond this


def softplus_exp_log(x: torch.Tensor) -> torch.Tensor:
    """softplus as max(x, log(1 + exp(min(x, 20)))): torch's linear branch above 20, no overflow,
    and Clip/Exp/Add/Log/Max only (onnxruntime's Softplus op and Greater+Where are slow)."""
    exp = torch.exp(torch.clamp(x, max=SOFTPLUS_LINEAR_ABOVE))
    return torch.maximum(x, torch.log(exp + 1.0))


def mish_exp_div(x: torch.Tensor, inplace: bool = False) -> torch.Tensor:
    """mish(x) = x tanh(softplus(x)) = x n / (n + 2) with n = e^x (e^x + 2): Exp, Mul, Div only."""
    e = torch.exp(torch.clamp(x, max=MISH_SATURATES_ABOVE))
    n = e * (e + 2.0)
    return x * (n / (n + 2.0))


@contextlib.contextmanager
def _traceable_mish():
    """While tracing, every F.mish (nn.Mish included) becomes `mish_exp_div`."""
    original = F.mish
    F.mish = mish_exp_div
    try:
        yield
    finally:
        F.mish = original


def _causal_conv_band(conv: nn.Conv1d, length: int) -> torch.Tensor:
    """Depthwise causal conv (d, 1, K) as a band (L_out, L_in, d): y_t = sum_s band[t, s] x_s."""
    weight = conv.weight.detach()[:, 0, :]  # (d, K)
    kernel = weight.shape[1]
    band = torch.zeros(length, length, weight.shape[0], dtype=weight.dtype)
    for t in range(length):
        for j in range(kernel):
            s = t - (kernel - 1) + j
            if s >= 0:
                band[t, s] = weight[:, j]
    return band


class _FusedMambaInner(torch.autograd.Function):
    """A Mamba block between in_proj and out_proj (causal conv, x and dt projections, selective
    scan, gate) as one `ai.fastdp::MambaInner` node when traced for ONNX (the custom op
    of fastdp/deploy/ops/fastdp_ops.c); the same computation in PyTorch otherwise. Inputs: xz
    (B, L, 2D); conv_t (K, D), conv_b (D); x_proj (R + 2N, D); dt_proj_t (R, D), dt_bias (D);
    A2 = A^T log2(e) (N, D); D (D)."""

    @staticmethod
    def forward(ctx, xz, conv_t, conv_b, x_proj, dt_proj_t, dt_bias, A2, D):
        u, z = xz.split(D.shape[0], dim=-1)
        u = F.silu(causal_depthwise_conv(u, conv_t.T.unsqueeze(1), conv_b))
        n_state = A2.shape[0]
        dt, B, C = (u @ x_proj.T).split([dt_proj_t.shape[0], n_state, n_state], dim=-1)
        A = (A2 / math.log2(math.e)).T
        return selective_scan_tokens(
            u, dt @ dt_proj_t + dt_bias, A, B, C, D, z, delta_softplus=True
        )

    @staticmethod
    def symbolic(g, xz, conv_t, conv_b, x_proj, dt_proj_t, dt_bias, A2, D):
        from fastdp.deploy.ops import DOMAIN, OP_TYPE

        out = g.op(f"{DOMAIN}::{OP_TYPE}", xz, conv_t, conv_b, x_proj, dt_proj_t, dt_bias, A2, D)
        sizes = xz.type().varyingSizes()  # (B, L, 2D) -> (B, L, D)
        return _typed_like(out, xz, [*sizes[:-1], D.type().varyingSizes()[0]])


def _typed_like(out, like, sizes):
    """Give a custom-op output `like`'s dtype with `sizes` (None: dynamic) for ONNX shape checks."""
    out.setType(like.type().with_sizes(sizes))
    return out


class _PointNormRelu(torch.autograd.Function):
    """relu(LayerNorm(x + bias)) of (M, C) rows: the `ai.fastdp::PointNormRelu` node when traced
    (one pass instead of onnxruntime's Gemm bias, LayerNormalization and Relu); torch otherwise."""

    @staticmethod
    def forward(ctx, x, bias, weight, norm_bias, eps):
        return F.relu(F.layer_norm(x + bias, x.shape[-1:], weight, norm_bias, float(eps[0])))

    @staticmethod
    def symbolic(g, x, bias, weight, norm_bias, eps):
        from fastdp.deploy.ops import DOMAIN

        out = g.op(f"{DOMAIN}::PointNormRelu", x, bias, weight, norm_bias, eps)
        return _typed_like(out, x, x.type().varyingSizes())


class _PointNormMaxRelu(torch.autograd.Function):
    """relu(max over points of LayerNorm(x + bias)), x (F, P, C) -> (F, C): DP3's last point
    layer and max-pool as the `ai.fastdp::PointNormMaxRelu` node when traced; torch otherwise."""

    @staticmethod
    def forward(ctx, x, bias, weight, norm_bias, eps):
        normed = F.layer_norm(x + bias, x.shape[-1:], weight, norm_bias, float(eps[0]))
        return F.relu(normed.amax(dim=1))

    @staticmethod
    def symbolic(g, x, bias, weight, norm_bias, eps):
        from fastdp.deploy.ops import DOMAIN

        out = g.op(f"{DOMAIN}::PointNormMaxRelu", x, bias, weight, norm_bias, eps)
        sizes = x.type().varyingSizes()
        return _typed_like(out, x, [sizes[0], sizes[2]])


def _conv_as_matmul(conv: nn.Conv1d, length: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A "same"-padded conv1d over L tokens as windows = shift @ x, y = windows @ weight + bias:
    shift (L K, L) selects token t + j - pad for row t K + j (zero rows in the padding), so
    (B, L K, H_in) reshapes to the windows (B, L, K H_in); weight (K H_in, H_out)."""
    weight = conv.weight.detach()  # (H_out, H_in, K)
    kernel, pad = weight.shape[-1], conv.padding[0]
    shift = torch.zeros(length * kernel, length, dtype=weight.dtype)
    for t in range(length):
        for j in range(kernel):
            if 0 <= t + j - pad < length:
                shift[t * kernel + j, t + j - pad] = 1.0
    return shift, weight.permute(2, 1, 0).reshape(-1, weight.shape[0]).contiguous()


class _MambaDenoiser(nn.Module):
    """`FastDPBackbone.prepare`/`denoise`, re-expressed for a small ONNX graph (same function)."""

    def __init__(self, backbone, timesteps: list[int], horizon: int, fused_scan: bool = False):
        super().__init__()
        self.backbone, self.fused_scan = backbone, fused_scan
        self.n_steps, self.n_layers = len(timesteps), len(backbone.layers)
        hidden = backbone.action_encoder.out_features
        with torch.no_grad():
            step_act = F.mish(backbone.step_embed(torch.tensor(timesteps)))  # (S, E)
            embed_dim = step_act.shape[1]
            weights = [layer.film.weight for layer in backbone.layers]  # each (2H, E + G)
            biases = [layer.film.bias for layer in backbone.layers]
            # constant part per (step, layer): W_E mish(e_s) + b, and the "1 +" of the scale
            const = torch.stack(
                [step_act @ w[:, :embed_dim].T + b for w, b in zip(weights, biases, strict=True)],
                dim=1,
            )  # (S, n_layers, 2H)
            const[..., :hidden] += 1.0
        self.register_buffer("film_const", const.reshape(self.n_steps, -1, hidden))
        self.register_buffer("film_weight", torch.cat([w[:, embed_dim:] for w in weights]).detach())
        shift, weight = _conv_as_matmul(backbone.head_conv, horizon)
        self.register_buffer("head_shift", shift)
        self.register_buffer("head_weight", weight)
        self.horizon, self.head_window = horizon, weight.shape[0]  # ints: constant reshapes
        for i, layer in enumerate(backbone.layers):
            self.register_buffer(f"conv_band_{i}", _causal_conv_band(layer.mixer.conv1d, horizon))
            A_t = -torch.exp(layer.mixer.A_log.detach()).T.contiguous()  # (N, d_inner)
            self.register_buffer(f"A_t_{i}", A_t)
            if fused_scan:  # the custom op's layouts (see _FusedMambaInner)
                mixer = layer.mixer
                fused = {
                    "conv_t": mixer.conv1d.weight[:, 0, :].T,
                    "x_proj": mixer.x_proj.weight,
                    "dt_proj_t": mixer.dt_proj.weight.T,
                    "A2": A_t * math.log2(math.e),
                }
                for name, value in fused.items():
                    self.register_buffer(f"{name}_{i}", value.detach().contiguous())

    def prepare(self, cond: torch.Tensor) -> list[torch.Tensor]:
        """cond (B, G) -> FiLM of every (step, layer, scale|bias), each (B, 1, H)."""
        batch, hidden = cond.shape[0], self.film_const.shape[-1]
        film = F.linear(mish_exp_div(cond), self.film_weight)  # (B, n_layers * 2H)
        film = film.reshape(batch, 1, -1, hidden) + self.film_const  # (B, S, n_layers * 2, H)
        film = film.reshape(batch, -1, hidden)  # (B, S * n_layers * 2, H)
        return list(film.split(1, dim=1))

    def denoise(self, sample: torch.Tensor, step: int, films: list[torch.Tensor]) -> torch.Tensor:
        model = self.backbone
        x = F.linear(sample, model.action_encoder.weight, model.action_encoder.bias)  # (B, L, H)
        for i, layer in enumerate(model.layers):
            j = 2 * (step * self.n_layers + i)
            h = torch.addcmul(films[j + 1], x, films[j])  # (1 + scale) * x + bias
            norm = layer.norm
            normed = F.layer_norm(h, norm.normalized_shape, norm.weight, norm.bias, norm.eps)
            x = h + self._mixer(i, layer.mixer, normed)
        norm = model.norm_f
        x = F.layer_norm(x, norm.normalized_shape, norm.weight, norm.bias, norm.eps)
        # the head conv as one matmul: the constant shift matrix gathers every token's window
        windows = (self.head_shift @ x).reshape(-1, self.horizon, self.head_window)
        x = mish_exp_div(windows @ self.head_weight + model.head_conv.bias)  # (B, L, H)
        return F.linear(x, model.head.weight, model.head.bias)

    def _mixer(self, i: int, mixer, x: torch.Tensor) -> torch.Tensor:
        """MambaBlock.forward for (B, L, d_model), written for ONNX Runtime."""
        d_inner, d_state = mixer.d_inner, mixer.d_state
        if self.fused_scan:
            xz = F.linear(x, mixer.in_proj.weight)  # (B, L, 2 d_inner)
            y = _FusedMambaInner.apply(
                xz, getattr(self, f"conv_t_{i}"), mixer.conv1d.bias, getattr(self, f"x_proj_{i}"),
                getattr(self, f"dt_proj_t_{i}"), mixer.dt_proj.bias, getattr(self, f"A2_{i}"),
                mixer.D,
            )  # fmt: skip
            return F.linear(y, mixer.out_proj.weight)
        u, z = F.linear(x, mixer.in_proj.weight).split(d_inner, dim=-1)  # (B, L, d_inner)
        band = getattr(self, f"conv_band_{i}")  # (L, L, d_inner)
        u = (u.unsqueeze(1) * band).sum(2) + mixer.conv1d.bias  # causal depthwise conv
        u = F.silu(u)
        dt, B, C = F.linear(u, mixer.x_proj.weight).split(
            [mixer.dt_rank, d_state, d_state], dim=-1
        )  # (B, L, R), (B, L, N), (B, L, N)
        delta = softplus_exp_log(F.linear(dt, mixer.dt_proj.weight, mixer.dt_proj.bias))
        decay = torch.exp(delta.unsqueeze(2) * getattr(self, f"A_t_{i}"))  # (B, L, N, d_inner)
        drive = B.unsqueeze(-1) * (delta * u).unsqueeze(2)  # (B, L, N, d_inner)
        decays, drives = decay.split(1, dim=1), drive.split(1, dim=1)  # L x (B, 1, N, d_inner)
        states = [drives[0]]
        for t in range(1, len(drives)):
            states.append(decays[t] * states[-1] + drives[t])
        states = torch.cat(states, dim=1)  # (B, L, N, d_inner)
        y = (C.unsqueeze(2) @ states).squeeze(2)  # (B, L, 1, N) @ (B, L, N, d_inner)
        y = torch.addcmul(y, u, mixer.D) * F.silu(z)
        return F.linear(y, mixer.out_proj.weight)


class _ObservationEncoder(nn.Module):
    """`policy.encode_observation` of the normalized observation, written for ONNX Runtime (same
    function): the point normalization is folded into the first linear; the points of all frames
    are one (B T_o N, C) matrix, so each linear and its bias become one Gemm; and the last ReLU
    runs after the max-pool, on (B T_o, 256) instead of (B T_o N, 256): ReLU is monotonic, so
    max(relu(x)) = relu(max(x)). fused: each layer is a MatMul and one fastdp custom op for
    bias + LayerNorm + ReLU (the last one with the max-pool)."""

    def __init__(self, policy, fused: bool = False):
        super().__init__()
        self.encoder, self.normalizer, self.fused = policy.obs_encoder, policy.normalizer, fused
        self.num_points = policy.config.num_points
        for i, layer in enumerate(self.encoder.point_mlp):  # eps as a tensor: a custom-op input
            self.register_buffer(f"eps_{i}", torch.tensor([layer.norm.eps], dtype=torch.float32))
        first = self.encoder.point_mlp[0].linear
        scale, offset = (torch.as_tensor(v) for v in self.normalizer.scale_offset("point_cloud"))
        dim = self.encoder.point_dim
        with torch.no_grad():  # W (s x + o) + b = (W diag s) x + (W o + b)
            weight = first.weight * scale[:dim]
            bias = first.bias + first.weight @ offset[:dim]
        self.register_buffer("first_weight", weight.contiguous())
        self.register_buffer("first_bias", bias)

    def forward(self, point_cloud: torch.Tensor, agent_pos: torch.Tensor) -> torch.Tensor:
        encoder = self.encoder
        x = point_cloud[..., : encoder.point_dim].reshape(-1, encoder.point_dim)
        last = len(encoder.point_mlp) - 1
        for i, layer in enumerate(encoder.point_mlp):
            weight, bias = (
                (self.first_weight, self.first_bias)
                if i == 0
                else (layer.linear.weight, layer.linear.bias)
            )
            norm, eps = layer.norm, getattr(self, f"eps_{i}")
            if self.fused:  # the matmul in onnxruntime, bias + norm + relu (+ max) in one op
                x = F.linear(x, weight)
                if i < last:
                    x = _PointNormRelu.apply(x, bias, norm.weight, norm.bias, eps)
                else:
                    x = x.reshape(-1, self.num_points, layer.linear.out_features)
                    pooled = _PointNormMaxRelu.apply(x, bias, norm.weight, norm.bias, eps)
                continue
            x = F.layer_norm(F.linear(x, weight, bias), norm.normalized_shape, norm.weight,
                             norm.bias, norm.eps)  # fmt: skip
            if i < last:
                x = F.relu(x)
            else:
                x = x.reshape(-1, self.num_points, layer.linear.out_features)
                pooled = F.relu(x.amax(dim=1))  # (B T_o, C)
        state = self.normalizer.normalize("agent_pos", agent_pos).flatten(0, 1)
        features = torch.cat([encoder.point_proj(pooled), encoder.state_mlp(state)], dim=-1)
        return features.reshape(point_cloud.shape[0], -1)  # (B, T_o * F)


class _BackboneDenoiser(nn.Module):
    """The backbone's own `prepare`/`denoise` (the U-Net)."""

    def __init__(self, backbone, timesteps: list[int]):
        super().__init__()
        self.backbone, self.timesteps = backbone, timesteps

    def prepare(self, cond: torch.Tensor):
        return self.backbone.prepare(self.timesteps, cond)

    def denoise(self, sample: torch.Tensor, step: int, context) -> torch.Tensor:
        return self.backbone.denoise(sample, step, context)


class ChunkGraph(nn.Module):
    """Traceable: (point_cloud, agent_pos, noise[, prior]) in env units -> actions (B, T_p, A).

    warm=False: DDIM over `timesteps` from the noise; warm=True: from
    sqrt(abar_k) (prior + warmup_std noise) at k = timesteps[0], as `FastDPPolicy.predict_action`.
    """

    def __init__(self, policy, timesteps: list[int], warm: bool, fused_scan: bool = False):
        super().__init__()
        self.policy, self.timesteps, self.warm = policy, list(timesteps), warm
        self.encoder = _ObservationEncoder(policy, fused=fused_scan)
        if policy.config.backbone == "mamba":
            self.denoiser = _MambaDenoiser(
                policy.model, self.timesteps, policy.config.horizon, fused_scan
            )
        else:
            self.denoiser = _BackboneDenoiser(policy.model, self.timesteps)

    def forward(self, point_cloud, agent_pos, noise, prior=None):
        policy, norm, cfg = self.policy, self.policy.normalizer, self.policy.config
        cond = self.encoder(point_cloud, agent_pos)  # (B, T_o * F)
        prior_n = norm.normalize("action", prior) if self.warm else None
        if policy.prior_encoder is not None:
            if prior_n is None:  # cold rows see the learned "no prior" embedding
                embedding = policy.prior_encoder.no_prior.expand(cond.shape[0], -1)
            else:
                embedding = policy.prior_encoder(prior_n, None)
            cond = torch.cat([cond, embedding], dim=-1)
        x = noise
        if self.warm:
            k = self.timesteps[0]
            x = math.sqrt(policy.scheduler._abar[k]) * (prior_n + cfg.warmup_std * noise)
        context = self.denoiser.prepare(cond)
        for i, t in enumerate(self.timesteps):
            prev = self.timesteps[i + 1] if i + 1 < len(self.timesteps) else -1
            x = policy.scheduler.step(self.denoiser.denoise(x, i, context), t, x, prev)
        return norm.unnormalize("action", x)


@dataclass
class ExportedGraph:
    kind: str  # "cold" | "warm"
    path: Path
    steps: int
    timesteps: list[int]
    nodes: int  # nodes in the ONNX file
    optimized_nodes: int = 0  # nodes after onnxruntime's ORT_ENABLE_ALL optimization
    max_abs_diff: float | None = None  # |ONNX - PyTorch| on random inputs, when verified


@dataclass
class ExportResult:
    graphs: list[ExportedGraph]
    metadata: dict[str, str] = field(default_factory=dict)


def export_run(run, out, **kwargs) -> ExportResult:
    """Load a run or checkpoint (EMA weights) and `export_policy` it; task taken from its config."""
    from fastdp.policy import FastDPPolicy, read_run_config

    config = read_run_config(run)
    policy = FastDPPolicy.from_pretrained(run, device="cpu")
    kwargs.setdefault("task", config.get("task"))
    return export_policy(policy, out, **kwargs)


def export_policy(
    policy,
    out,
    *,
    num_steps: int | None = None,
    warmup: bool | None = None,
    warmup_steps: int | None = None,
    opset: int = MIN_OPSET,
    task: str | None = None,
    verify: bool = True,
    fused_scan: bool = False,
) -> ExportResult:
    """Write `out` (cold graph) and, with warm-up, `out`'s `.warm.onnx` sibling; check and verify.

    num_steps / warmup_steps: DDIM steps of cold / warm chunks (default: the policy config's);
    warmup: export the warm graph (default: config.warmup); verify: compare with predict_action;
    fused_scan: one `ai.fastdp::MambaInner` custom-op node per Mamba block and the PointNorm ops
    in the encoder (fastdp.deploy builds their library with the system C compiler on load).
    """
    import onnx

    from fastdp.deploy.onnx_policy import METADATA_FORMAT, warm_graph_path

    out = Path(out)
    if out.suffix != ".onnx":
        raise FastDPError(f"the output must be a .onnx file, got {out}")
    max_opset = torch.onnx._constants.ONNX_MAX_OPSET
    if not MIN_OPSET <= opset <= max_opset:
        raise FastDPError(f"--opset must be in {MIN_OPSET}..{max_opset}, got {opset}")
    cfg, scheduler = policy.config, policy.scheduler
    if fused_scan and cfg.backbone != "mamba":
        raise FastDPError(f"--fused-scan is for the mamba backbone; this policy is {cfg.backbone}")
    policy = policy.to("cpu").eval()
    cold_steps = scheduler.inference_timesteps(
        cfg.num_inference_steps if num_steps is None else num_steps
    )
    warmup = cfg.warmup if warmup is None else warmup
    start = policy.warmup_start_timestep
    warm_steps = scheduler.warm_timesteps(
        start, cfg.warmup_steps if warmup_steps is None else warmup_steps
    )
    point_channels = len(policy.normalizer.scale_offset("point_cloud")[0])
    metadata = {
        "format": METADATA_FORMAT,
        "fastdp_version": fastdp.__version__,
        "task": task or "",
        "backbone": cfg.backbone,
        "n_obs_steps": cfg.n_obs_steps,
        "horizon": cfg.horizon,
        "n_action_steps": cfg.n_action_steps,
        "action_dim": cfg.action_dim,
        "agent_pos_dim": cfg.agent_pos_dim,
        "num_points": cfg.num_points,
        "point_dim": point_channels,
        "steps": len(cold_steps),
        "timesteps": ",".join(map(str, cold_steps)),
        "warmup": "true" if warmup else "false",
        "warmup_steps": len(warm_steps),
        "warmup_timesteps": ",".join(map(str, warm_steps)),
        "warmup_std": cfg.warmup_std,
        "warmup_prior": cfg.warmup_prior,
        "warmup_start": cfg.warmup_start,
        "warmup_start_timestep": start,
        "condition_on_prior": "true" if cfg.condition_on_prior else "false",
        "prediction_type": cfg.prediction_type,
        "opset": opset,
        "fused_scan": "true" if fused_scan else "false",
    }
    metadata = {key: str(value) for key, value in metadata.items()}
    out.parent.mkdir(parents=True, exist_ok=True)
    plans = [("cold", out, cold_steps)]
    if warmup:
        plans.append(("warm", warm_graph_path(out), warm_steps))
    elif warm_graph_path(out).exists():
        warm_graph_path(out).unlink()  # a stale warm graph of an earlier export would be loaded
    graphs = []
    for kind, path, timesteps in plans:
        graph = ChunkGraph(policy, timesteps, warm=kind == "warm", fused_scan=fused_scan).eval()
        _export_graph(graph, path, kind, opset, {**metadata, "graph": kind}, fused_scan)
        model = onnx.load(str(path))
        onnx.checker.check_model(model, full_check=True)
        graphs.append(ExportedGraph(kind, path, len(timesteps), timesteps, len(model.graph.node)))
    _inspect(policy, graphs, out, verify)
    return ExportResult(graphs, metadata)


def example_inputs(policy, batch: int = 1, seed: int = 0, warm: bool = True):
    """Random inputs in environment units inside the normalizer's range: dict of float32 tensors."""
    cfg, norm = policy.config, policy.normalizer
    gen = torch.Generator().manual_seed(seed)
    point_channels = len(norm.scale_offset("point_cloud")[0])

    def within(key: str, shape: tuple[int, ...]) -> torch.Tensor:
        lo, hi = (torch.as_tensor(v) for v in norm.stats(key))
        return lo + (hi - lo) * torch.rand(*shape, lo.shape[0], generator=gen)

    T_o, T_p = cfg.n_obs_steps, cfg.horizon
    inputs = {
        "point_cloud": within("point_cloud", (batch, T_o, cfg.num_points)),
        "agent_pos": within("agent_pos", (batch, T_o)),
        "noise": torch.randn(batch, T_p, cfg.action_dim, generator=gen),
    }
    assert inputs["point_cloud"].shape[-1] == point_channels
    if warm:
        inputs["prior"] = within("action", (batch, T_p))
    return inputs


def _export_graph(
    graph: ChunkGraph, path: Path, kind: str, opset: int, metadata: dict, fused_scan: bool
) -> None:
    """Trace `graph` to `path` (atomically) with a dynamic batch axis and the metadata props."""
    import onnx

    from fastdp.deploy.ops import DOMAIN

    names = INPUTS_WARM if kind == "warm" else INPUTS_COLD
    args = tuple(example_inputs(graph.policy, batch=2, warm=kind == "warm").values())
    dynamic = {name: {0: "batch"} for name in (*names, OUTPUT)}
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with torch.no_grad(), _traceable_mish(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # tracer warnings about Python floats are expected
            torch.onnx.export(
                graph, args, str(tmp), dynamo=False, opset_version=opset,
                input_names=list(names), output_names=[OUTPUT], dynamic_axes=dynamic,
                do_constant_folding=True, custom_opsets={DOMAIN: 1} if fused_scan else None,
            )  # fmt: skip
        model = onnx.load(str(tmp))
        model.producer_name, model.producer_version = "fastdp", fastdp.__version__
        model.doc_string = f"fastdp {metadata['backbone']} policy, {kind} start"
        onnx.helper.set_model_props(model, metadata)
        onnx.save(model, str(tmp))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _inspect(policy, graphs: list[ExportedGraph], out: Path, verify: bool) -> None:
    """Count the nodes onnxruntime runs (ORT_ENABLE_ALL) and, with verify, set each graph's
    max |ONNX - PyTorch| over a random batch of 3."""
    import onnx

    from fastdp.deploy import OnnxPolicy

    with tempfile.TemporaryDirectory() as cache:
        onnx_policy = OnnxPolicy(out, cache_dir=cache)  # the cache holds the optimized graphs
        for graph in graphs:
            graph.optimized_nodes = len(
                onnx.load(onnx_policy.optimized_paths[graph.kind]).graph.node
            )
            if verify:
                graph.max_abs_diff = _max_abs_diff(policy, onnx_policy, graph)


def _max_abs_diff(policy, onnx_policy, graph: ExportedGraph) -> float:
    warm = graph.kind == "warm"
    inputs = example_inputs(policy, batch=3, seed=1, warm=warm)
    obs = {k: inputs[k] for k in ("point_cloud", "agent_pos")}
    reference = policy.predict_action(
        obs,
        warm_start=inputs.get("prior"),
        noise=inputs["noise"],
        num_steps=None if warm else graph.steps,
        warmup_steps=graph.steps if warm else None,
    ).numpy()
    actions = onnx_policy(
        {k: v.numpy() for k, v in obs.items()},
        inputs["prior"].numpy() if warm else None,
        inputs["noise"].numpy(),
    )
    return float(np.abs(actions - reference).max())
