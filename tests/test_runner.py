"""The closed-loop runner: chunk bookkeeping, warm-start priors, vector-env determinism, crashes."""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import pytest

from fastdp.rollout.runner import ChunkEnvFactory, EpisodeState, run_episodes

T_O, T_P, T_A, A = 2, 8, 4, 2


class CounterEnv(gym.Env):
    """agent_pos = [steps so far, first coordinate of the last action]; episode length by seed.

    Reward 1 per step, success from step 5 on, terminates after `3 + 4 * (seed % 3)` steps,
    so rows of a vector env finish at different times.
    """

    observation_space = gym.spaces.Dict(
        {
            "agent_pos": gym.spaces.Box(-np.inf, np.inf, (2,), np.float32),
            "point_cloud": gym.spaces.Box(-np.inf, np.inf, (4, 3), np.float32),
        }
    )
    action_space = gym.spaces.Box(-np.inf, np.inf, (A,), np.float32)

    def _obs(self):
        pos = np.array([self.t, self.last], dtype=np.float32)
        return {"agent_pos": pos, "point_cloud": np.full((4, 3), self.seed_, np.float32)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.seed_, self.t, self.last = seed, 0, -1.0
        self.length = 3 + 4 * (seed % 3)
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        self.last = float(action[0])
        return self._obs(), 1.0, self.t >= self.length, False, {"success": self.t >= 5}


class ScriptedPolicy:
    """Chunk value i at env step t is `100 * t + i`; records what the runner passed."""

    n_obs_steps, horizon, n_action_steps, action_dim = T_O, T_P, T_A, A

    def __init__(self, warmup: bool = True, warmup_prior: str = "history"):
        self.warmup, self.warmup_prior = warmup, warmup_prior
        self.calls: list[dict] = []

    def __call__(self, obs, prior, noise, prior_mask=None):
        t = obs["agent_pos"][:, -1, 0]  # (B,) newest observation's step counter
        seeds = obs["point_cloud"][:, 0, 0, 0].astype(int)
        batch = len(t)
        mask = np.ones(batch, bool) if prior_mask is None else np.asarray(prior_mask)
        if prior is None:
            mask = np.zeros(batch, bool)
        for b in range(batch):
            self.calls.append(
                {
                    "seed": int(seeds[b]),
                    "t": int(t[b]),
                    "last_action": float(obs["agent_pos"][b, -1, 1]),
                    "prior": None if not mask[b] else prior[b, :, 0].copy(),
                    "noise": noise[b].copy(),
                    "obs_t": obs["agent_pos"][b, :, 0].copy(),
                }
            )
        chunk = 100.0 * t[:, None] + np.arange(T_P)[None, :]  # (B, T_p)
        return np.repeat(chunk[:, :, None], A, axis=2).astype(np.float32)  # (B, T_p, A)


def counter_factory(**kwargs):
    return ChunkEnvFactory(
        make_base=CounterEnv, n_obs_steps=T_O, n_action_steps=T_A, max_episode_steps=50, **kwargs
    )


def calls_of(policy, seed):
    return [c for c in policy.calls if c["seed"] == seed]


def test_replans_every_n_action_steps_and_executes_first_actions():
    policy = ScriptedPolicy()
    results, calls = run_episodes(policy, counter_factory(), episodes=3, seed=0)
    # seed 2 -> 11 steps: chunks planned at t = 0, 4, 8; the last one is cut after 3 actions
    episode = calls_of(policy, 2)
    assert [c["t"] for c in episode] == [0, 4, 8]
    # the action seen after each chunk is its T_a-th value: 100 * t + (T_a - 1)
    assert [c["last_action"] for c in episode] == [-1.0, 3.0, 403.0]
    # observation history: T_o newest step counters, the first observation repeated at reset
    assert [list(c["obs_t"]) for c in episode] == [[0, 0], [3, 4], [7, 8]]
    assert [(r.seed, r.steps, r.n_chunks) for r in results] == [(0, 3, 1), (1, 7, 2), (2, 11, 3)]
    assert [r.episode_return for r in results] == [3.0, 7.0, 11.0]
    assert [r.steps_to_success for r in results] == [None, 5, 5]
    assert [r.success for r in results] == [False, True, True]
    assert len(calls) == 6 and all(c.batch == 1 for c in calls)


def test_history_prior_is_executed_actions_padded_with_the_earliest():
    policy = ScriptedPolicy(warmup_prior="history")
    run_episodes(policy, counter_factory(), episodes=3, seed=0)
    priors = [c["prior"] for c in calls_of(policy, 2)]
    assert priors[0] is None  # cold first chunk
    np.testing.assert_array_equal(priors[1], [0, 0, 0, 0, 0, 1, 2, 3])
    np.testing.assert_array_equal(priors[2], [0, 1, 2, 3, 400, 401, 402, 403])


def test_plan_prior_is_previous_chunk_shifted_with_tail_repeated():
    policy = ScriptedPolicy(warmup_prior="plan")
    run_episodes(policy, counter_factory(), episodes=3, seed=0)
    priors = [c["prior"] for c in calls_of(policy, 2)]
    assert priors[0] is None
    np.testing.assert_array_equal(priors[1], [4, 5, 6, 7, 7, 7, 7, 7])
    np.testing.assert_array_equal(priors[2], [404, 405, 406, 407, 407, 407, 407, 407])


def test_no_prior_without_warmup_and_reset_between_episodes():
    policy = ScriptedPolicy(warmup=False)
    run_episodes(policy, counter_factory(), episodes=3, seed=0)
    assert all(c["prior"] is None for c in policy.calls)
    warm = ScriptedPolicy()
    # one worker plays episodes 0, 1, 2 in turn: each starts cold at t=0 with a fresh history
    run_episodes(warm, counter_factory(), episodes=3, seed=0, workers=1)
    starts = [c for c in warm.calls if c["t"] == 0]
    assert [c["seed"] for c in starts] == [0, 1, 2]
    assert all(c["prior"] is None and c["last_action"] == -1.0 for c in starts)


def test_noise_comes_from_the_episode_generator():
    policy = ScriptedPolicy()
    run_episodes(policy, counter_factory(), episodes=3, seed=7)
    rng = np.random.default_rng([7, 2])  # episode index 2 -> env seed 9
    for call in calls_of(policy, 9):
        np.testing.assert_array_equal(call["noise"], rng.standard_normal((T_P, A)).astype("f4"))


def test_mixed_batches_and_worker_count_do_not_change_results():
    one, two = ScriptedPolicy(), ScriptedPolicy()
    res1, _ = run_episodes(one, counter_factory(), episodes=5, seed=3, workers=1)
    res2, calls2 = run_episodes(two, counter_factory(), episodes=5, seed=3, workers=2)
    assert max(c.batch for c in calls2) == 2
    assert any(0 < c.n_warm < c.batch for c in calls2)  # cold and warm rows in one call
    key = lambda c: (c["seed"], c["t"])  # noqa: E731
    for a, b in zip(sorted(one.calls, key=key), sorted(two.calls, key=key), strict=True):
        assert key(a) == key(b)
        np.testing.assert_array_equal(a["noise"], b["noise"])
        if a["prior"] is None:
            assert b["prior"] is None
        else:
            np.testing.assert_array_equal(a["prior"], b["prior"])
    summary = lambda rs: [(r.seed, r.steps, r.episode_return, r.success) for r in rs]  # noqa: E731
    assert summary(res1) == summary(res2)


def test_episode_state_history_longer_than_horizon_keeps_last_actions():
    state = EpisodeState(index=0, seed=0, horizon=4)
    from fastdp.rollout.runner import StepLog

    for k in range(3):
        chunk = np.arange(4, dtype=np.float32)[:, None] + 10 * k  # (T_p=4, A=1)
        state.absorb(chunk, StepLog(actions=[chunk[0], chunk[1]], rewards=[0, 0], success=[0, 0]))
    np.testing.assert_array_equal(state.prior("history")[:, 0], [10, 11, 20, 21])
    np.testing.assert_array_equal(state.prior("plan")[:, 0], [22, 23, 23, 23])
    with pytest.raises(ValueError, match="unknown warm-start prior"):
        state.prior("future")


class FailAt(gym.Wrapper):
    """Raises in step number `step` of the episode with env seed `seed` (in reset if step=0)."""

    def __init__(self, env, seed, step):
        super().__init__(env)
        self.fail_seed, self.fail_step = seed, step

    def reset(self, *, seed=None, options=None):
        self.armed, self.t = seed == self.fail_seed, 0
        if self.armed and self.fail_step == 0:
            raise RuntimeError("simulator blew up in reset")
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        self.t += 1
        if self.armed and self.t == self.fail_step:
            raise RuntimeError(f"simulator blew up at step {self.t}")
        return self.env.step(action)


@pytest.mark.parametrize("workers", [1, 2])
def test_env_crash_is_a_failed_episode_and_the_rest_go_on(workers):
    wrappers = (
        functools.partial(FailAt, seed=1, step=6),
        functools.partial(FailAt, seed=3, step=0),
    )
    results, _ = run_episodes(
        ScriptedPolicy(), counter_factory(wrappers=wrappers), episodes=5, seed=0, workers=workers
    )
    assert [r.seed for r in results] == [0, 1, 2, 3, 4]
    assert "RuntimeError: simulator blew up at step 6" in results[1].error
    # chunk 2 crashed at its 2nd action: step 5 (a success) is booked, the episode still fails
    assert results[1].steps == 5 and not results[1].success
    assert "RuntimeError: simulator blew up in reset" in results[3].error
    assert results[3].steps == 0
    ok = [results[i] for i in (0, 2, 4)]
    assert all(r.error is None for r in ok)
    assert [r.steps for r in ok] == [3, 11, 7]  # the env rebuilt after a crash plays on normally


def test_prior_rule_is_one_function_shared_with_the_deploy_runtime():
    from fastdp.deploy.prior import WARMUP_PRIORS, warm_start_prior

    assert WARMUP_PRIORS == ("history", "plan")
    executed = [np.array([v], np.float32) for v in (1, 2, 3)]
    chunk = np.arange(4, dtype=np.float32)[:, None] + 10  # (T_p=4, A=1)
    np.testing.assert_array_equal(
        warm_start_prior("history", executed, chunk, 3, 4)[:, 0], [1, 1, 2, 3]
    )
    np.testing.assert_array_equal(warm_start_prior("plan", executed, chunk, 3, 4)[:, 0], [13] * 4)
    np.testing.assert_array_equal(warm_start_prior("plan", executed, chunk, 4, 4)[:, 0], [13] * 4)
    assert warm_start_prior("history", [], chunk, 0, 4) is None  # cold first chunk
    assert warm_start_prior("plan", executed, None, 0, 4) is None
