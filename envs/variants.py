"""Parameterised ManiSkill tabletop tasks: one registered env per family, knobs as kwargs.

Each class subclasses the built-in task and changes it only through ManiSkill's hooks
(`_load_agent`, `_load_scene`, `_initialize_episode`, `evaluate`). Every knob defaults to the built-in
value, and a nominal variant draws the same random numbers in the same order as the
built-in task, so its seeded episodes are identical to the built-in ones.

Knobs (constructor kwargs, i.e. a setting's `env_kwargs`):

==========================  ==========  ========  ========  ==========
knob                        PickCube    PushCube  PullCube  StackCube
==========================  ==========  ========  ========  ==========
cube_half_size (m)          0.02        0.02      0.02      0.02
spawn_half_size (m, xy)     0.1         0.1       0.1       0.1
goal_thresh (m)             0.025       -         -         -
goal_radius (m)             -           0.1       0.1       -
cube_density (kg/m^3)       1000        1000      1000      1000
distractor (bool)           False       False     False     - (cube B plays that role)
robot_init_qpos_noise       0.02        0.02      0.02      0.02
==========================  ==========  ========  ========  ==========

The distractor is a yellow cube of the same size, placed in the workspace away from the
primary cube and from the path it must travel; it is never the target. With it, `evaluate`
also reports `distractor_moved` (moved more than 1 cm in xy) and `is_distractor_grasped`.
"""
from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.envs.tasks.tabletop.pick_cube import PickCubeEnv
from mani_skill.envs.tasks.tabletop.pull_cube import PullCubeEnv
from mani_skill.envs.tasks.tabletop.push_cube import PushCubeEnv
from mani_skill.envs.tasks.tabletop.stack_cube import StackCubeEnv
from mani_skill.envs.utils import randomization
from mani_skill.utils import common
from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs import Actor, Pose
from transforms3d.euler import euler2quat

from envs import lean

NOMINAL_DENSITY = 1000.0
"""SAPIEN's default density for collision shapes (kg/m^3): the built-in cubes' density."""
DISTRACTOR_COLOR = (1.0, 0.8, 0.0, 1.0)
DISTRACTOR_MOVED_THRESH = 0.01
"""xy displacement (m) above which the distractor counts as moved (acted upon)."""
_FINGER_CLEARANCE = 0.03
"""Extra keep-out (m) around the primary cube's path so the open gripper does not hit the distractor."""
_DISTRACTOR_TRIALS = 64


def _check_positive(name: str, value: float, allow_zero: bool = False) -> float:
    if not (value >= 0 if allow_zero else value > 0):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be {bound}, got {value!r}")
    return float(value)


def _scale_density(actor: Actor, density: float) -> None:
    """Give a (uniform) actor `density`: scale its mass and inertia by density / nominal."""
    if density == NOMINAL_DENSITY:
        return
    factor = density / NOMINAL_DENSITY
    # ManiSkill's Actor exposes a mass setter but no inertia setter; it keeps the SAPIEN bodies in `_bodies`.
    for body in actor._bodies:
        body.mass = body.mass * factor
        body.inertia = body.inertia * factor


def _segment_distance(points: torch.Tensor, start: torch.Tensor, end: torch.Tensor) -> torch.Tensor:
    """Distance from points (B, K, 2) to the segments start->end (B, 2) -> (B, K)."""
    seg = (end - start)[:, None, :]
    rel = points - start[:, None, :]
    t = ((rel * seg).sum(-1) / seg.pow(2).sum(-1).clamp_min(1e-12)).clamp(0.0, 1.0)
    return torch.linalg.norm(rel - t[..., None] * seg, dim=-1)


class _LeanAgentMixin:
    """Loads the task's agent as ManiSkill does, then switches it to `envs.lean`'s CPU fast paths
    (results identical; on every scene build, reconfigures included)."""

    def _load_agent(self, options: dict, *args, **kwargs):
        super()._load_agent(options, *args, **kwargs)
        lean.adopt(self.agent)


class _DistractorMixin:
    """Builds, places and evaluates the optional distractor cube of the single-cube tasks."""

    distractor: Actor | None

    def _build_distractor(self, enabled: bool, half_size: float, density: float) -> None:
        self.distractor = None
        if not enabled:
            return
        self.distractor = actors.build_cube(
            self.scene,
            half_size=half_size,
            color=list(DISTRACTOR_COLOR),
            name="distractor",
            initial_pose=sapien.Pose(p=[0.5, 0.5, half_size]),
        )
        _scale_density(self.distractor, density)
        self._distractor_init_xy = torch.zeros((self.num_envs, 2), device=self.device)

    def _place_distractor(
        self, env_idx: torch.Tensor, keep_out_start: torch.Tensor, keep_out_end: torch.Tensor,
        half_size: float, region_half: tuple[float, float], center: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        """Place the distractor uniformly in the xy box `center` +- `region_half`, at least a cube
        diagonal plus finger clearance away from the keep-out segments start->end (B, 2)."""
        if self.distractor is None:
            return
        b = len(env_idx)
        half = torch.tensor(region_half)
        candidates = (torch.rand((b, _DISTRACTOR_TRIALS, 2)) * 2 - 1) * half + torch.tensor(center)
        clearance = 2 * np.sqrt(2) * half_size + _FINGER_CLEARANCE
        dist = _segment_distance(candidates, keep_out_start, keep_out_end)
        ok = dist > clearance
        # first valid candidate; where none is valid, the one farthest from the path
        pick = torch.where(ok.any(1), ok.float().argmax(1), dist.argmax(1))
        xy = candidates[torch.arange(b), pick]
        xyz = torch.cat([xy, torch.full((b, 1), half_size)], dim=1)
        qs = randomization.random_quaternions(b, lock_x=True, lock_y=True)
        self.distractor.set_pose(Pose.create_from_pq(xyz, qs))
        self._distractor_init_xy[env_idx] = xy.to(self._distractor_init_xy.device)

    def _distractor_info(self) -> dict[str, torch.Tensor]:
        if self.distractor is None:
            return {}
        moved = torch.linalg.norm(self.distractor.pose.p[:, :2] - self._distractor_init_xy, dim=1)
        return {
            "distractor_moved": moved > DISTRACTOR_MOVED_THRESH,
            "is_distractor_grasped": self.agent.is_grasping(self.distractor),
        }


@register_env("SECL-PickCube-v1", max_episode_steps=50)
class SECLPickCubeEnv(_LeanAgentMixin, _DistractorMixin, PickCubeEnv):
    """PickCube-v1 with cube size, spawn region, goal tolerance, density and a distractor as knobs."""

    def __init__(
        self, *args, cube_half_size: float = 0.02, spawn_half_size: float = 0.1,
        goal_thresh: float = 0.025, cube_density: float = NOMINAL_DENSITY,
        distractor: bool = False, **kwargs,
    ):
        self._knob_cube_half_size = _check_positive("cube_half_size", cube_half_size)
        self._knob_spawn_half_size = _check_positive("spawn_half_size", spawn_half_size, allow_zero=True)
        self._knob_goal_thresh = _check_positive("goal_thresh", goal_thresh)
        self.cube_density = _check_positive("cube_density", cube_density)
        self.has_distractor = bool(distractor)
        super().__init__(*args, **kwargs)

    def _load_scene(self, options: dict):
        # PickCubeEnv.__init__ reads these from its per-robot config; the knobs replace them.
        self.cube_half_size = self._knob_cube_half_size
        self.goal_thresh = self._knob_goal_thresh
        self.cube_spawn_half_size = self._knob_spawn_half_size
        super()._load_scene(options)
        _scale_density(self.cube, self.cube_density)
        self._build_distractor(self.has_distractor, self.cube_half_size, self.cube_density)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        with torch.device(self.device):
            if self.distractor is not None:
                cube_xy = self.cube.pose.p[env_idx, :2]
                region = max(self.cube_spawn_half_size, 0.1)
                self._place_distractor(
                    env_idx, cube_xy, cube_xy, self.cube_half_size, (region, region + 0.05),
                    center=tuple(self.cube_spawn_center),
                )

    def evaluate(self):
        return {**super().evaluate(), **self._distractor_info()}


class _SlideCubeMixin(_DistractorMixin):
    """Push/Pull: the cube spawns in +-spawn_half_size and the goal sits `direction` * (0.1 + goal_radius) along x."""

    goal_direction: float

    def _init_slide_knobs(self, cube_half_size, spawn_half_size, goal_radius, cube_density, distractor):
        # PushCubeEnv/PullCubeEnv keep these as class attributes; instance attributes override them.
        self.cube_half_size = _check_positive("cube_half_size", cube_half_size)
        self.spawn_half_size = _check_positive("spawn_half_size", spawn_half_size, allow_zero=True)
        self.goal_radius = _check_positive("goal_radius", goal_radius)
        self.cube_density = _check_positive("cube_density", cube_density)
        self.has_distractor = bool(distractor)

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        _scale_density(self.obj, self.cube_density)
        self._build_distractor(self.has_distractor, self.cube_half_size, self.cube_density)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        # Same draws in the same order as the built-in task, with the spawn half-size as a knob.
        with torch.device(self.device):
            b = len(env_idx)
            self.table_scene.initialize(env_idx)
            s = self.spawn_half_size
            xyz = torch.zeros((b, 3))
            xyz[..., :2] = torch.rand((b, 2)) * (2 * s) - s
            xyz[..., 2] = self.cube_half_size
            self.obj.set_pose(Pose.create_from_pq(p=xyz, q=[1, 0, 0, 0]))
            offset = torch.tensor([self.goal_direction * (0.1 + self.goal_radius), 0, 0])
            goal = xyz + offset
            goal[..., 2] = 1e-3
            self.goal_region.set_pose(Pose.create_from_pq(p=goal, q=euler2quat(0, np.pi / 2, 0)))
            # keep out of the path: from where the gripper starts pushing/pulling to the goal
            approach = torch.tensor([-self.goal_direction * (self.cube_half_size + 0.05), 0])
            region = max(s, 0.1)
            self._place_distractor(
                env_idx, xyz[:, :2] + approach, goal[:, :2], self.cube_half_size, (region, region + 0.05)
            )

    def evaluate(self):
        return {**super().evaluate(), **self._distractor_info()}


@register_env("SECL-PushCube-v1", max_episode_steps=50)
class SECLPushCubeEnv(_LeanAgentMixin, _SlideCubeMixin, PushCubeEnv):
    """PushCube-v1 with cube size, spawn region, goal radius, density and a distractor as knobs."""

    goal_direction = 1.0

    def __init__(
        self, *args, cube_half_size: float = 0.02, spawn_half_size: float = 0.1,
        goal_radius: float = 0.1, cube_density: float = NOMINAL_DENSITY,
        distractor: bool = False, **kwargs,
    ):
        self._init_slide_knobs(cube_half_size, spawn_half_size, goal_radius, cube_density, distractor)
        super().__init__(*args, **kwargs)


@register_env("SECL-PullCube-v1", max_episode_steps=50)
class SECLPullCubeEnv(_LeanAgentMixin, _SlideCubeMixin, PullCubeEnv):
    """PullCube-v1 with cube size, spawn region, goal radius, density and a distractor as knobs."""

    goal_direction = -1.0

    def __init__(
        self, *args, cube_half_size: float = 0.02, spawn_half_size: float = 0.1,
        goal_radius: float = 0.1, cube_density: float = NOMINAL_DENSITY,
        distractor: bool = False, **kwargs,
    ):
        self._init_slide_knobs(cube_half_size, spawn_half_size, goal_radius, cube_density, distractor)
        super().__init__(*args, **kwargs)


@register_env("SECL-StackCube-v1", max_episode_steps=50)
class SECLStackCubeEnv(_LeanAgentMixin, StackCubeEnv):
    """StackCube-v1 with cube size, spawn region and density as knobs.

    It takes no distractor: cube B is already a second cube that must not be picked.
    """

    distractor = None

    def __init__(
        self, *args, cube_half_size: float = 0.02, spawn_half_size: float = 0.1,
        cube_density: float = NOMINAL_DENSITY, **kwargs,
    ):
        self._knob_cube_half_size = _check_positive("cube_half_size", cube_half_size)
        self.spawn_half_size = _check_positive("spawn_half_size", spawn_half_size, allow_zero=True)
        self.cube_density = _check_positive("cube_density", cube_density)
        super().__init__(*args, **kwargs)

    def _load_scene(self, options: dict):
        # StackCubeEnv hard-codes 0.02 m cubes here; rebuilt with the knob.
        h = self._knob_cube_half_size
        self.cube_half_size = common.to_tensor([h] * 3, device=self.device)
        self.table_scene = TableSceneBuilder(env=self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        self.cubeA = actors.build_cube(
            self.scene, half_size=h, color=[1, 0, 0, 1], name="cubeA", initial_pose=sapien.Pose(p=[0, 0, 0.1])
        )
        self.cubeB = actors.build_cube(
            self.scene, half_size=h, color=[0, 1, 0, 1], name="cubeB", initial_pose=sapien.Pose(p=[1, 0, 0.1])
        )
        _scale_density(self.cubeA, self.cube_density)
        _scale_density(self.cubeB, self.cube_density)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        # Same draws in the same order as the built-in task, with spawn half-size and cube size as knobs.
        with torch.device(self.device):
            b = len(env_idx)
            self.table_scene.initialize(env_idx)
            h, s = self._knob_cube_half_size, self.spawn_half_size
            xyz = torch.zeros((b, 3))
            xyz[:, 2] = h
            xy = torch.rand((b, 2)) * (2 * s) - s
            sampler = randomization.UniformPlacementSampler(
                bounds=[[-s, -2 * s], [s, 2 * s]], batch_size=b, device=self.device
            )
            radius = torch.linalg.norm(torch.tensor([h, h])) + 0.001
            cube_a_xy = xy + sampler.sample(radius, 100)
            cube_b_xy = xy + sampler.sample(radius, 100, verbose=False)
            xyz[:, :2] = cube_a_xy
            qs = randomization.random_quaternions(b, lock_x=True, lock_y=True, lock_z=False)
            self.cubeA.set_pose(Pose.create_from_pq(p=xyz.clone(), q=qs))
            xyz[:, :2] = cube_b_xy
            qs = randomization.random_quaternions(b, lock_x=True, lock_y=True, lock_z=False)
            self.cubeB.set_pose(Pose.create_from_pq(p=xyz, q=qs))


VARIANT_CLASSES = {
    "pick_cube": SECLPickCubeEnv,
    "push_cube": SECLPushCubeEnv,
    "pull_cube": SECLPullCubeEnv,
    "stack_cube": SECLStackCubeEnv,
}
BASE_CLASSES = {
    "pick_cube": PickCubeEnv,
    "push_cube": PushCubeEnv,
    "pull_cube": PullCubeEnv,
    "stack_cube": StackCubeEnv,
}
"""The built-in task each family's env must derive from (a setting's env_id is checked against it)."""
