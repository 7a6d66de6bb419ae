"""Simulation only: the task registry, Meta-World and Adroit envs, point-cloud observations,
action chunks, scripted experts and the GL backend choice (made when the first renderer is).

Imports no other fastdp subpackage (only fastdp.errors).
"""

from fastdp.envs.chunk import ActionChunkWrapper
from fastdp.envs.gl import configure_gl
from fastdp.envs.make import make_env, make_expert
from fastdp.envs.pointcloud import FRAME_SIZE, NUM_POINTS, RENDER_SIZE, PointCloudObservation
from fastdp.envs.registry import TaskSpec, get_task, list_tasks

__all__ = [
    "FRAME_SIZE",
    "NUM_POINTS",
    "RENDER_SIZE",
    "ActionChunkWrapper",
    "PointCloudObservation",
    "TaskSpec",
    "configure_gl",
    "get_task",
    "list_tasks",
    "make_env",
    "make_expert",
]
