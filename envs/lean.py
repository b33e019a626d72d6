"""Leaner CPU versions of two ManiSkill hot spots, with results identical to the originals.

On the CPU, ManiSkill steps one env with many tiny torch ops, and two of its methods spent
most of a step's time on work whose result is never used or is known without it (measured on
this project's 2-core machine, 2026-12-17, `python -m bench.profile`):

- `PDEEPosController.set_action` (the arm of `pd_ee_delta_pos`) computes the end effector's
  pose in the robot's base frame twice per step: once as the IK target's origin, and once as
  `current_pose` for `Kinematics.compute_ik`, whose CPU branch (pinocchio) ignores it. Each
  costs a pose inverse and a pose product. `LeanEEPosController` computes it once, and keeps
  the inverse of the robot's root pose while that pose is unchanged (a fixed-base arm's root
  moves only when an episode resets it).
- `Panda.is_grasping` computes both fingers' contact directions and angles before it combines
  them with the contact forces. When either finger's force is below `min_force` the answer is
  False whatever the angles, which is the case at most steps. `LeanGrasp.is_grasping` returns
  it without the angles.

Both classes add behaviour only (methods, and the controller's cached root inverse), so
`adopt(agent)` switches an already built agent and its arm controller to them (`__class__`
assignment). The `SECL-*-v1` envs call it from `_load_agent`,
so every scene they build, and every rebuild of it (`reconfigure`), uses them. On the GPU
simulator (a batch of envs, where the shortcut would need a device-to-host sync each step) both
defer to ManiSkill's code. `tests/test_envs_sim.py` checks that observations, successes and
grasp flags are bit-identical with and without them.
"""
from __future__ import annotations

import functools

import torch
from mani_skill.agents.controllers.pd_ee_pose import PDEEPosController
from mani_skill.agents.robots.panda.panda import Panda
from mani_skill.utils.structs import Pose

__all__ = ["LeanEEPosController", "LeanGrasp", "adopt", "lean_agent_class"]


class LeanEEPosController(PDEEPosController):
    """`PDEEPosController` whose CPU `set_action` computes the base-frame end-effector pose once."""

    _root_raw: torch.Tensor | None = None
    _root_inv: Pose | None = None

    @property
    def ee_pose_at_base(self) -> Pose:
        if self.scene.gpu_sim_enabled:  # a cache check there would be a device sync per step
            return super().ee_pose_at_base
        root = self.root_link.pose
        raw = root.raw_pose
        if self._root_raw is None or not torch.equal(raw, self._root_raw):
            self._root_raw, self._root_inv = raw.clone(), root.inv()
        return self._root_inv * self.ee_pose

    def set_action(self, action) -> None:
        if self.scene.gpu_sim_enabled:
            return super().set_action(action)
        # ManiSkill's CPU path, less the `current_pose` argument its pinocchio IK never reads
        action = self._preprocess_action(action)
        self._step = 0
        self._start_qpos = self.qpos
        prev_ee_pose_at_base = self._target_pose if self.config.use_target else self.ee_pose_at_base
        self._target_pose = self.compute_target_pose(prev_ee_pose_at_base, action)
        self._target_qpos = self.kinematics.compute_ik(
            pose=self._target_pose, q0=self.articulation.get_qpos(), is_delta_pose=False,
            solver_config=self.config.delta_solver_config,
        )
        if self._target_qpos is None:
            self._target_qpos = self._start_qpos
        if self.config.interpolate:
            self._step_size = (self._target_qpos - self._start_qpos) / self._sim_steps
        else:
            self.set_drive_targets(self._target_qpos)


class LeanGrasp:
    """Mixin for a `Panda` (or a subclass that keeps its grasp test, such as the wrist-camera
    Panda of StackCube): a CPU `is_grasping` that skips the contact angles when a finger's force
    already says no."""

    def is_grasping(self, object, min_force: float = 0.5, max_angle: float = 85) -> torch.Tensor:
        if self.scene.gpu_sim_enabled:
            return super().is_grasping(object, min_force, max_angle)
        lforce = torch.linalg.norm(self.scene.get_pairwise_contact_forces(self.finger1_link, object), axis=1)
        rforce = torch.linalg.norm(self.scene.get_pairwise_contact_forces(self.finger2_link, object), axis=1)
        if not bool(torch.logical_and(lforce >= min_force, rforce >= min_force).any()):
            return torch.zeros_like(lforce, dtype=torch.bool)
        return super().is_grasping(object, min_force, max_angle)


@functools.cache
def lean_agent_class(cls: type) -> type:
    """`cls` with `LeanGrasp` in front (one class per agent class, so the MRO is ManiSkill's own)."""
    return type(f"Lean{cls.__name__}", (LeanGrasp, cls), {"__doc__": f"{cls.__name__} with `LeanGrasp`."})


def adopt(agent) -> None:
    """Switch a built agent whose grasp test is `Panda.is_grasping` to `lean_agent_class`, and each
    of its controllers' `PDEEPosController` arms (exactly that class) to `LeanEEPosController`.
    Anything else is left as it is."""
    cls = type(agent)
    if issubclass(cls, Panda) and not issubclass(cls, LeanGrasp) and cls.is_grasping is Panda.is_grasping:
        agent.__class__ = lean_agent_class(cls)
    for controller in getattr(agent, "controllers", {}).values():
        for part in getattr(controller, "controllers", {"": controller}).values():
            if type(part) is PDEEPosController:
                part.__class__ = LeanEEPosController
