"""FastDPPolicy: sizes, DDIM against its closed form, loss, sampling, warm-up, runner callable."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from fastdp.data import LimitsNormalizer
from fastdp.errors import FastDPError
from fastdp.policy import FastDPPolicy, PolicyConfig, TorchChunkPolicy
from fastdp.policy.encoder import DP3Encoder
from fastdp.policy.scheduler import DDIMScheduler
from fastdp.policy.unet import UNET_SMALL_DOWN_DIMS, ConditionalUnet1D

TINY = dict(num_points=32, encoder_channels=(8, 16, 16), encoder_out_dim=8, state_mlp_dims=(8, 8),
            diffusion_step_embed_dim=16, hidden_dim=16, n_layers=2, d_state=4)  # fmt: skip
TINY_UNET = dict(TINY, backbone="unet", unet_down_dims=(16, 32), unet_kernel_size=3)


def make_normalizer(action_dim=4, agent_pos_dim=9, seed=0) -> LimitsNormalizer:
    rng = np.random.default_rng(seed)
    return LimitsNormalizer.fit(
        {
            "point_cloud": rng.uniform(-0.5, 0.5, size=(200, 3)),
            "agent_pos": rng.uniform(-1, 1, size=(200, agent_pos_dim)),
            "action": rng.uniform(-2, 2, size=(200, action_dim)),
        }
    )


def make_obs(batch=2, cfg=PolicyConfig(**TINY), seed=0) -> dict:
    g = torch.Generator().manual_seed(seed)
    t_o = cfg.n_obs_steps
    return {
        "point_cloud": torch.rand(batch, t_o, cfg.num_points, 3, generator=g) - 0.5,
        "agent_pos": torch.rand(batch, t_o, cfg.agent_pos_dim, generator=g) * 2 - 1,
    }


def make_batch(batch=4, cfg=PolicyConfig(**TINY), seed=0) -> dict:
    g = torch.Generator().manual_seed(seed + 100)
    shape = (batch, cfg.horizon, cfg.action_dim)
    return {
        "obs": make_obs(batch, cfg, seed),
        "action": torch.rand(shape, generator=g) * 4 - 2,
        "prior_action": torch.rand(shape, generator=g) * 4 - 2,
        "prior_valid": torch.tensor([1.0, 0.0] * (batch // 2)),
    }


def n_params(module) -> int:
    return sum(p.numel() for p in module.parameters())


# ---- sizes -------------------------------------------------------------------------------------
def test_default_metaworld_policy_has_1_8m_parameters():
    plain = FastDPPolicy(PolicyConfig(), make_normalizer())
    assert 1.6e6 <= n_params(plain) <= 2.0e6
    with_prior = FastDPPolicy(PolicyConfig(condition_on_prior=True), make_normalizer())
    assert 0.1e6 <= n_params(with_prior) - n_params(plain) <= 0.2e6


def test_unet_sizes_match_dp3_and_the_small_preset():
    encoder = n_params(DP3Encoder(agent_pos_dim=9))
    with torch.device("meta"):  # shapes only, no memory
        dp3 = ConditionalUnet1D(4, 256)
        small = ConditionalUnet1D(4, 256, UNET_SMALL_DOWN_DIMS)
    assert 250e6 <= n_params(dp3) + encoder <= 260e6
    assert 34.5e6 <= n_params(small) + encoder <= 36.5e6  # the paper's U-Net: 35.51M


# ---- DDIM --------------------------------------------------------------------------------------
def test_squaredcos_schedule_matches_closed_form():
    sched = DDIMScheduler()

    def f(t):
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    expected = torch.tensor([f((t + 1) / 100) / f(0) for t in range(100)], dtype=torch.float64)
    torch.testing.assert_close(sched.alphas_cumprod.double()[:99], expected[:99], rtol=1e-5, atol=0)
    assert sched.betas.max() <= 0.999
    assert sched.inference_timesteps(10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    assert sched.inference_timesteps(3) == [66, 33, 0]


@pytest.mark.parametrize("prediction_type", ["sample", "epsilon"])
def test_ddim_step_matches_closed_form(prediction_type):
    sched = DDIMScheduler(prediction_type=prediction_type)
    g = torch.Generator().manual_seed(0)
    sample, output = torch.randn(3, 8, 4, generator=g), torch.randn(3, 8, 4, generator=g) * 2
    abar = sched.alphas_cumprod.double()
    for t, prev in [(90, 80), (5, 4), (0, -1)]:
        a_t, a_prev = abar[t], abar[prev] if prev >= 0 else torch.tensor(1.0, dtype=torch.float64)
        x, m = sample.double(), output.double()
        if prediction_type == "sample":
            x0, eps = m, (x - a_t.sqrt() * m) / (1 - a_t).sqrt()
        else:
            x0, eps = (x - (1 - a_t).sqrt() * m) / a_t.sqrt(), m
        expected = a_prev.sqrt() * x0.clamp(-1, 1) + (1 - a_prev).sqrt() * eps
        got = sched.step(output, t, sample, prev)
        torch.testing.assert_close(got.double(), expected, atol=1e-5, rtol=1e-5)
    # the last step (to alpha = 1) returns the clipped clean-sample estimate
    torch.testing.assert_close(
        DDIMScheduler().step(output, 0, sample, -1), output.clamp(-1, 1), atol=1e-6, rtol=0
    )


def test_ddim_with_an_exact_denoiser_recovers_the_sample():
    sched = DDIMScheduler(prediction_type="epsilon")
    g = torch.Generator().manual_seed(1)
    x0, noise = torch.rand(2, 8, 4, generator=g) * 2 - 1, torch.randn(2, 8, 4, generator=g)
    ts = sched.inference_timesteps(10)
    x = sched.add_noise(x0, noise, torch.full((2,), ts[0]))
    for i, t in enumerate(ts):
        abar = sched.alphas_cumprod[t]
        eps = (x - abar.sqrt() * x0) / (1 - abar).sqrt()  # what a perfect model would predict
        x = sched.step(eps, t, x, ts[i + 1] if i + 1 < len(ts) else -1)
    torch.testing.assert_close(x, x0, atol=1e-5, rtol=0)


def test_add_noise_and_warm_start_timesteps():
    sched = DDIMScheduler()
    x0, noise, t = torch.ones(2, 3), torch.full((2, 3), 2.0), torch.tensor([0, 50])
    abar = sched.alphas_cumprod[t][:, None]
    expected = (abar.sqrt() + 2 * (1 - abar).sqrt()).expand(2, 3)
    torch.testing.assert_close(sched.add_noise(x0, noise, t), expected)
    ratio = ((1 - sched.alphas_cumprod) / sched.alphas_cumprod).sqrt()
    k = sched.matched_timestep(0.1)
    assert k == int((ratio - 0.1).abs().argmin()) and 3 <= k <= 7  # design.md: about t=5
    assert sched.start_timestep("matched", 0.1) == k
    assert sched.start_timestep("0.3", 0.1) == 30
    assert sched.start_timestep("1", 0.1) == 99
    with pytest.raises(FastDPError, match="warmup_start"):
        sched.start_timestep("early", 0.1)
    assert sched.warm_timesteps(5, 5) == [5, 4, 2, 1, 0]
    assert sched.warm_timesteps(30, 3) == [30, 15, 0]
    assert sched.warm_timesteps(2, 5) == [2, 1, 0]  # never more steps than timesteps


# ---- loss --------------------------------------------------------------------------------------
@pytest.mark.parametrize("overrides", [TINY, TINY_UNET, dict(TINY, prediction_type="epsilon")])
def test_compute_loss_is_differentiable_everywhere(overrides):
    torch.manual_seed(0)
    cfg = PolicyConfig(**overrides, condition_on_prior=True, prior_dropout=0.0)
    policy = FastDPPolicy(cfg, make_normalizer())
    loss = policy.compute_loss(make_batch(cfg=cfg))  # prior_valid alternates 1, 0
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    no_grad = [n for n, p in policy.named_parameters() if p.grad is None or not p.grad.any()]
    assert no_grad == []


@pytest.mark.parametrize("overrides", [TINY, TINY_UNET])
def test_a_batch_with_shared_frames_gives_the_plain_batchs_loss_and_gradients(overrides):
    """Windows b and b + 1 share a frame (T_o = 2): the encoder sees it once, same numbers."""
    cfg = PolicyConfig(**overrides, condition_on_prior=True, prior_dropout=0.0)
    policy = FastDPPolicy(cfg, make_normalizer())
    plain = make_batch(batch=6, cfg=cfg)
    clouds = plain["obs"]["point_cloud"]  # (6, 2, N, C): make window b's last frame b + 1's first
    frames = torch.cat([clouds[:1, 0], clouds[:, 1]])  # (7, N, C): the 7 distinct frames
    plain["obs"]["point_cloud"] = torch.stack([frames[:-1], frames[1:]], dim=1)
    shared = {**plain, "obs": {**plain["obs"], "point_cloud": frames}}
    shared["obs"]["frame_index"] = torch.arange(6)[:, None] + torch.arange(2)  # (6, 2)
    results = []
    for batch in (plain, shared):
        policy.zero_grad()
        torch.manual_seed(5)  # the same diffusion noise and timesteps
        loss = policy.compute_loss(batch)
        loss.backward()
        results.append((loss.detach(), {n: p.grad.clone() for n, p in policy.named_parameters()}))
    torch.testing.assert_close(results[1][0], results[0][0], rtol=1e-6, atol=1e-7)
    for name, grad in results[0][1].items():
        torch.testing.assert_close(results[1][1][name], grad, rtol=1e-4, atol=1e-7, msg=name)
    with pytest.raises(FastDPError, match="frame_index"):
        shared["obs"]["frame_index"] = shared["obs"]["frame_index"][:, :1]
        policy.compute_loss(shared)


def test_prior_dropout_one_never_shows_the_prior():
    cfg = PolicyConfig(**TINY, condition_on_prior=True, prior_dropout=1.0)
    policy = FastDPPolicy(cfg, make_normalizer())
    policy.compute_loss(make_batch(cfg=cfg)).backward()
    assert policy.prior_encoder.no_prior.grad.abs().sum() > 0
    assert all(p.grad is None or not p.grad.any() for p in policy.prior_encoder.mlp.parameters())


def test_a_few_optimizer_steps_lower_the_loss_on_a_fixed_batch():
    torch.manual_seed(0)
    policy = FastDPPolicy(PolicyConfig(**TINY), make_normalizer())
    batch = make_batch(batch=8)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=3e-3)

    def loss_at_fixed_noise():
        torch.manual_seed(123)
        return policy.compute_loss(batch)

    before = loss_at_fixed_noise().item()
    for _ in range(60):
        optimizer.zero_grad()
        policy.compute_loss(batch).backward()
        optimizer.step()
    assert loss_at_fixed_noise().item() < 0.75 * before


# ---- sampling ----------------------------------------------------------------------------------
@pytest.mark.parametrize("overrides", [TINY, TINY_UNET])
def test_predict_action_shape_units_and_determinism(overrides):
    torch.manual_seed(0)
    cfg = PolicyConfig(**overrides)
    norm = make_normalizer()
    policy = FastDPPolicy(cfg, norm).eval()
    obs = make_obs(3, cfg)
    a1 = policy.predict_action(obs, generator=torch.Generator().manual_seed(7))
    a2 = policy.predict_action(obs, generator=torch.Generator().manual_seed(7))
    a3 = policy.predict_action(obs, generator=torch.Generator().manual_seed(8))
    assert a1.shape == (3, cfg.horizon, cfg.action_dim)
    assert torch.equal(a1, a2) and not torch.equal(a1, a3)
    lo, hi = norm.stats("action")  # clip_sample keeps actions inside the training range
    assert (a1 >= torch.from_numpy(lo) - 1e-5).all() and (a1 <= torch.from_numpy(hi) + 1e-5).all()
    noise = torch.randn(3, cfg.horizon, cfg.action_dim)
    assert torch.equal(
        policy.predict_action(obs, noise=noise), policy.predict_action(obs, noise=noise)
    )


class Recorder:
    """Wraps model.denoise and the encoder to record what sampling did."""

    def __init__(self, policy):
        self.inputs, self.encoder_calls = [], 0
        denoise = policy.model.denoise

        def recording_denoise(sample, step, context):
            self.inputs.append(sample.clone())
            return denoise(sample, step, context)

        policy.model.denoise = recording_denoise
        policy.obs_encoder.register_forward_hook(lambda *_: self._count())

    def _count(self):
        self.encoder_calls += 1


def test_default_warm_start_is_a_forward_process_sample_of_the_prior_at_k30():
    """The default chosen from benchmarks/results/warmup (docs/evaluation.md): history prior,
    start at 0.3 of the schedule, noise of that timestep, 5 DDIM steps; first chunk cold, 10."""
    cfg = PolicyConfig(**TINY)
    assert (cfg.warmup, cfg.warmup_prior, cfg.warmup_start, cfg.warmup_std) == (
        True, "history", "0.3", None
    )  # fmt: skip
    assert (cfg.warmup_steps, cfg.num_inference_steps) == (5, 10)
    norm = make_normalizer()
    policy = FastDPPolicy(cfg, norm).eval()
    record = Recorder(policy)
    obs, noise = make_obs(2, cfg), torch.randn(2, cfg.horizon, cfg.action_dim)
    prior = torch.rand(2, cfg.horizon, cfg.action_dim) * 4 - 2  # environment units
    policy.predict_action(obs, warm_start=prior, noise=noise)
    abar = policy.scheduler.alphas_cumprod[30]
    expected = abar.sqrt() * norm.normalize("action", prior) + (1 - abar).sqrt() * noise
    assert policy.warmup_start_timestep == 30
    torch.testing.assert_close(record.inputs[0], expected)
    assert len(record.inputs) == cfg.warmup_steps and record.encoder_calls == 1

    record.inputs.clear()
    policy.predict_action(obs, noise=noise)  # cold: pure noise, num_inference_steps
    assert torch.equal(record.inputs[0], noise) and len(record.inputs) == cfg.num_inference_steps
    record.inputs.clear()
    policy.predict_action(obs, warm_start=prior, noise=noise, warmup_steps=3, num_steps=4)
    assert len(record.inputs) == 3


def test_papers_warm_start_begins_at_the_matched_timestep_around_the_prior():
    cfg = PolicyConfig(**TINY, warmup_start="matched", warmup_std=0.1)
    norm = make_normalizer()
    policy = FastDPPolicy(cfg, norm).eval()
    record = Recorder(policy)
    obs, noise = make_obs(2, cfg), torch.randn(2, cfg.horizon, cfg.action_dim)
    prior = torch.rand(2, cfg.horizon, cfg.action_dim) * 4 - 2
    policy.predict_action(obs, warm_start=prior, noise=noise)
    k = policy.scheduler.matched_timestep(0.1)
    abar = policy.scheduler.alphas_cumprod[k]
    expected = abar.sqrt() * (norm.normalize("action", prior) + 0.1 * noise)
    assert k == 5
    torch.testing.assert_close(record.inputs[0], expected)
    fraction = FastDPPolicy(dataclasses.replace(cfg, warmup_start="0.3"), norm)
    assert fraction.warmup_start_timestep == 30 and fraction.warmup_noise_std == 0.1
    with pytest.raises(FastDPError, match="matched' needs a numeric warmup_std"):
        FastDPPolicy(dataclasses.replace(cfg, warmup_std=None), norm)


def test_mixed_batch_rows_match_their_own_warm_or_cold_run():
    cfg = PolicyConfig(**TINY, condition_on_prior=True)
    policy = FastDPPolicy(cfg, make_normalizer()).eval()
    record = Recorder(policy)
    obs, noise = make_obs(3, cfg), torch.randn(3, cfg.horizon, cfg.action_dim)
    prior = torch.rand(3, cfg.horizon, cfg.action_dim)
    mask = torch.tensor([True, False, True])
    mixed = policy.predict_action(obs, warm_start=prior, noise=noise, warm_start_mask=mask)
    assert record.encoder_calls == 1
    warm = policy.predict_action(obs, warm_start=prior, noise=noise)
    prior_nan = prior.clone()
    prior_nan[:] = float("nan")  # masked-out rows are ignored, whatever they hold
    cold = policy.predict_action(
        obs, warm_start=prior_nan, noise=noise, warm_start_mask=torch.zeros(3, dtype=torch.bool)
    )
    torch.testing.assert_close(mixed[mask], warm[mask])
    torch.testing.assert_close(mixed[~mask], cold[~mask])
    assert torch.isfinite(cold).all()


def test_bad_inputs_raise_one_clear_error():
    cfg = PolicyConfig(**TINY)
    policy = FastDPPolicy(cfg, make_normalizer())
    obs = make_obs(1, cfg)
    with pytest.raises(FastDPError, match="agent_pos"):
        policy.predict_action({**obs, "agent_pos": torch.zeros(1, 2, 7)})
    with pytest.raises(FastDPError, match="no 'point_cloud'"):
        policy.predict_action({"agent_pos": obs["agent_pos"]})
    with pytest.raises(FastDPError, match="backbone"):
        FastDPPolicy(dataclasses.replace(cfg, backbone="transformer"), make_normalizer())
    with pytest.raises(FastDPError, match="divisible"):
        FastDPPolicy(PolicyConfig(**dict(TINY_UNET, horizon=5)), make_normalizer())


# ---- runner callable ---------------------------------------------------------------------------
def test_torch_chunk_policy_is_the_numpy_runner_callable():
    cfg = PolicyConfig(**TINY)
    policy = FastDPPolicy(cfg, make_normalizer()).eval()
    runner = TorchChunkPolicy(policy, warmup_steps=3)
    assert (runner.n_obs_steps, runner.horizon, runner.n_action_steps, runner.action_dim) == (
        2, 8, 4, 4,
    )  # fmt: skip
    assert runner.warmup is True and runner.warmup_prior == "history"
    obs = {k: v.numpy() for k, v in make_obs(2, cfg).items()}
    noise = np.random.default_rng(0).standard_normal((2, 8, 4)).astype(np.float32)
    prior = np.random.default_rng(1).uniform(-1, 1, (2, 8, 4)).astype(np.float32)
    cold = runner(obs, None, noise)
    assert cold.dtype == np.float32 and cold.shape == (2, 8, 4)
    expected = policy.predict_action({k: torch.from_numpy(v) for k, v in obs.items()},
                                     noise=torch.from_numpy(noise))  # fmt: skip
    np.testing.assert_array_equal(cold, expected.numpy())
    warm = runner(obs, prior, noise)
    mixed = runner(obs, prior, noise, prior_mask=np.array([False, True]))
    # a row's result does not depend on the others (up to float rounding of the batch size)
    np.testing.assert_allclose(mixed[0], cold[0], atol=1e-5, rtol=0)
    np.testing.assert_allclose(mixed[1], warm[1], atol=1e-5, rtol=0)
    assert not np.array_equal(warm[0], cold[0])
    no_warmup = TorchChunkPolicy(policy, warmup=False)
    np.testing.assert_array_equal(no_warmup(obs, prior, noise), cold)
