"""Build environments and experts from task ids."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from fastdp.envs import metaworld as mw
from fastdp.envs.pointcloud import SAMPLERS, PointCloudObservation
from fastdp.envs.registry import get_task
from fastdp.errors import FastDPError

OBS_TYPES = ("pointcloud", "state")


def make_env(
    task_id: str,
    obs: str = "pointcloud",
    num_points: int = 512,
    camera: str | None = None,
    image: bool = False,
    use_rgb: bool = False,
    sampler: str = "fps",
    seed: int | None = None,
    max_episode_steps: int | None = None,
    render_size: int = 128,
) -> gym.Env:
    """A Gymnasium env for `task_id`.

    obs="pointcloud": Dict observation (`point_cloud`, `agent_pos`, `image` with image=True);
    obs="state": the simulator's state vector (what the expert reads). `seed` seeds the first
    reset that is called without one; `info["success"]` and `info["full_state"]` at every step.
    """
    spec = get_task(task_id)
    if obs not in OBS_TYPES:
        raise FastDPError(f"unknown observation type '{obs}'; use one of: {', '.join(OBS_TYPES)}")
    if sampler not in SAMPLERS:
        raise FastDPError(f"unknown sampler '{sampler}'; use one of: {', '.join(SAMPLERS)}")
    steps = spec.max_episode_steps if max_episode_steps is None else int(max_episode_steps)
    if steps < 1:
        raise FastDPError(f"max_episode_steps must be at least 1, got {steps}")
    if spec.suite == "adroit":
        from fastdp.envs.adroit import make_adroit_env

        return make_adroit_env(
            spec,
            obs=obs,
            num_points=num_points,
            camera=camera,
            image=image,
            use_rgb=use_rgb,
            sampler=sampler,
            seed=seed,
            max_episode_steps=steps,
            render_size=render_size,
        )
    env = mw.MetaWorldTaskEnv(spec.env_id, max_episode_steps=steps, seed=seed)
    if obs == "state":
        return env
    return PointCloudObservation(
        env,
        camera=camera or spec.default_camera,
        num_points=num_points,
        crop=(np.array(mw.CROP_LOW), np.array(mw.CROP_HIGH)),
        sampler=sampler,
        use_rgb=use_rgb,
        image=image,
        render_size=render_size,
        agent_pos_fn=mw.metaworld_agent_pos,
        full_state_fn=mw.metaworld_full_state,
    )


def make_expert(task_id: str) -> mw.MetaWorldExpert:
    """The scripted expert of `task_id`: `expert.act(info["full_state"]) -> action`."""
    spec = get_task(task_id)
    if spec.expert is None:
        raise FastDPError(
            f"task '{spec.id}' has no scripted expert; import recorded demonstrations instead"
        )
    return mw.MetaWorldExpert(spec.env_id)
