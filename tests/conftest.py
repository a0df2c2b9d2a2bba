"""Shared fixtures: the world of DESIGN §3, hand-built scenes, a BatchedEnv that flies them, the scripts
under tools/ as modules (`load_tool`), and a bound on a block's CPU time (`bounded_cpu`).

BatchedEnv has no public "fly this scene" entry point; `hand_env` swaps the env's `scenes` attribute (a
`SceneSource`) for `FixedScenes`, a duck-typed stand-in that hands out the given scenes in order, so the
normal reset path (`physics.set_scenes`, obstacle tables, targets) loads them.
"""

from __future__ import annotations

import os

# as the CLI does (flightgnn/cli): spinning OpenMP threads starve when other processes hold the cores; set
# before anything imports torch
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import contextlib
import importlib.util
import time
from pathlib import Path

import numpy as np
import pytest

from flightgnn.config import load_world
from flightgnn.env import BatchedEnv
from flightgnn.scene import Scene


@pytest.fixture(scope="session")
def world():
    return load_world()


@pytest.fixture(scope="session")
def load_tool():
    """name -> the module tools/<name>.py (the tools are scripts, not a package)."""

    def load(name: str):
        spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parents[1] / "tools" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod

    return load


@pytest.fixture(scope="session")
def bounded_cpu():
    """bounded_cpu(seconds, what): a `with` block that must spend under `seconds` of this thread's CPU time,
    a bound on its work that holds however busy the machine is (wall time would count the other jobs too)."""

    @contextlib.contextmanager
    def bound(seconds: float, what: object = "the block"):
        t0 = time.thread_time()
        yield
        used = time.thread_time() - t0
        assert used < seconds, f"{what}: {used:.1f} s of CPU time, bound {seconds} s"

    return bound


class FixedScenes:
    """Stand-in for `flightgnn.env.SceneSource`: scenes in the given order, cycling."""

    def __init__(self, scenes: list[Scene]):
        self._scenes = list(scenes)
        self._next = 0

    def reseed(self, seed: int) -> None:
        self._next = 0

    def draw(self, n: int) -> list[Scene]:
        out = [self._scenes[(self._next + k) % len(self._scenes)] for k in range(n)]
        self._next += n
        return out


@pytest.fixture
def make_scene(world):
    """make_scene(starts, targets, box_centers=(), box_halves=()) -> Scene in the world's arena."""

    def make(starts, targets, box_centers=(), box_halves=()) -> Scene:
        return Scene(
            scenario="custom",
            seed=None,
            arena_low_m=np.array(world.arena.low_m, float),
            arena_high_m=np.array(world.arena.high_m, float),
            box_center_m=np.array(box_centers, float).reshape(-1, 3),
            box_half_m=np.array(box_halves, float).reshape(-1, 3),
            starts_m=np.array(starts, float).reshape(-1, 3),
            targets_m=np.array(targets, float).reshape(-1, 3),
        )

    return make


@pytest.fixture
def hand_env():
    """hand_env(*scenes) -> BatchedEnv(num_envs=1) reset on scenes[0]; each further reset() takes the next."""
    envs = []

    def make(*scenes: Scene) -> BatchedEnv:
        first = scenes[0]
        env = BatchedEnv("easy", num_envs=1, num_uavs=first.num_uavs, num_obstacles=first.num_boxes, nthread=1)
        env.scenes = FixedScenes(scenes)
        env.reset()
        envs.append(env)
        return env

    yield make
    for env in envs:
        env.close()
