"""Leaner CPU versions of two ManiSkill hot spots, with results identical to the originals.

On the CPU, ManiSkill steps one env with many tiny torch ops, and two of its methods spent
most of a step's time on work whose result is never used or is known without it (see
docs/benchmarks.md, "Simulator fast paths", and `python -m bench.profile`):

- `PDEEPosController.set_action` (the arm of `pd_ee_delta_pos`) computes the end effector's
  pose in the robot's base frame twice per step: once as the IK target's origin, and once as
  `current_pose` for `Kinematics.compute_ik`, whose CPU branch (pinocchio) ignores it. Each
  costs a pose inverse and a pose product. `LeanEEPosController` computes it once, and keeps
  the inverse of the robot's root pose while that pose is unchanged (a fixed-base arm's root
  moves only when an episode resets it). Its two pose products a step (that pose, and the
  target: the action's translation applied to it) are `pose_product`: ManiSkill's
  `Pose.__mul__` for one env, term for term in float32 scalars, so the same roundings in the
  same order, without about 60 tiny torch ops each.
- `Panda.is_grasping` computes both fingers' contact directions and angles before it combines
  them with the contact forces. When either finger's force is below `min_force` the answer is
  False whatever the angles, which is the case at most steps. `LeanGrasp.is_grasping` returns
  it without the angles, and otherwise computes the angles from the forces it already has
  (ManiSkill's own functions on the same values) instead of querying the contacts again.

Both classes add behaviour only (methods, and the controller's cached root inverse), so
`adopt(agent)` switches an already built agent and its arm controller to them (`__class__`
assignment). The `SECL-*-v1` envs call it from `_load_agent`,
so every scene they build, and every rebuild of it (`reconfigure`), uses them. On the GPU
simulator (a batch of envs, where the shortcut would need a device-to-host sync each step) both
defer to ManiSkill's code. `tests/test_envs_sim.py` checks that observations, successes and
grasp flags are bit-identical with and without them, and checks `pose_product` against
`Pose.__mul__` bit for bit.
"""
from __future__ import annotations

import functools

import numpy as np
import torch
from mani_skill.agents.controllers.pd_ee_pose import PDEEPosController
from mani_skill.agents.robots.panda.panda import Panda
from mani_skill.utils import common
from mani_skill.utils.geometry.rotation_conversions import quaternion_to_matrix
from mani_skill.utils.structs import Pose

__all__ = ["LeanEEPosController", "LeanGrasp", "adopt", "lean_agent_class", "pose_product"]

_ZERO = np.float32(0.0)
_IDENTITY_Q = np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32)  # the rotation of a translation-only pose


def _raw_multiply(a, b) -> tuple:
    """`rotation_conversions.quaternion_raw_multiply` for one pair, in the same order of operations."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def pose_product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Raw poses (7,) float32 [p, q (wxyz)]: `a * b` exactly as ManiSkill's `Pose.__mul__`
    computes it for one env (`quaternion_multiply`, `quaternion_apply`). numpy float32 scalars
    round each product and sum as torch's float32 ops do, so the result is bit-identical (no
    Python numbers in the arithmetic: numpy 1.x would promote a float32 scalar to float64)."""
    if a.dtype != np.float32 or b.dtype != np.float32:
        raise TypeError(f"pose_product needs float32 poses, got {a.dtype} and {b.dtype}")
    aq, bq = tuple(a[3:]), tuple(b[3:])
    q = _raw_multiply(aq, bq)
    if q[0] < 0:  # standardize_quaternion
        q = tuple(-c for c in q)
    inverse = (aq[0], -aq[1], -aq[2], -aq[3])  # quaternion_invert's q * [1, -1, -1, -1], exactly
    rotated = _raw_multiply(_raw_multiply(aq, (_ZERO, *tuple(b[:3]))), inverse)
    p = tuple(pa + r for pa, r in zip(tuple(a[:3]), rotated[1:]))
    return np.array(p + q, dtype=np.float32)


def _pose(raw: np.ndarray) -> Pose:
    return Pose(raw_pose=torch.from_numpy(raw)[None])


class LeanEEPosController(PDEEPosController):
    """`PDEEPosController` whose CPU `set_action` computes the base-frame end-effector pose once."""

    _root_raw: torch.Tensor | None = None
    _root_inv: np.ndarray | None = None  # raw pose (7,) of the root pose's inverse

    @property
    def ee_pose_at_base(self) -> Pose:
        if self.scene.gpu_sim_enabled:  # a cache check there would be a device sync per step
            return super().ee_pose_at_base
        root = self.root_link.pose
        raw = root.raw_pose
        if self._root_raw is None or not torch.equal(raw, self._root_raw):
            self._root_raw, self._root_inv = raw.clone(), root.inv().raw_pose[0].numpy().copy()
        return _pose(pose_product(self._root_inv, self.ee_pose.raw_pose[0].numpy()))

    def compute_target_pose(self, prev_ee_pose_at_base: Pose, action) -> Pose:
        raw = prev_ee_pose_at_base.raw_pose
        if (self.scene.gpu_sim_enabled or not self.config.use_delta or raw.dtype != torch.float32
                or action.dtype != torch.float32 or self.config.frame not in ("root_translation", "body_translation")):
            return super().compute_target_pose(prev_ee_pose_at_base, action)
        delta = np.concatenate([action[0].numpy(), _IDENTITY_Q])  # Pose.create(action): no rotation
        prev = raw[0].numpy()
        if self.config.frame == "root_translation":
            return _pose(pose_product(delta, prev))
        return _pose(pose_product(prev, delta))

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
        l_forces = self.scene.get_pairwise_contact_forces(self.finger1_link, object)
        r_forces = self.scene.get_pairwise_contact_forces(self.finger2_link, object)
        lforce, rforce = torch.linalg.norm(l_forces, axis=1), torch.linalg.norm(r_forces, axis=1)
        if not bool(torch.logical_and(lforce >= min_force, rforce >= min_force).any()):
            return torch.zeros_like(lforce, dtype=torch.bool)
        # Panda.is_grasping from here, on the forces above: the fingers' opening directions are
        # column 1 of their rotation matrices (to_transformation_matrix()[..., :3, 1])
        ldirection = quaternion_to_matrix(self.finger1_link.pose.q)[..., :, 1]
        rdirection = -quaternion_to_matrix(self.finger2_link.pose.q)[..., :, 1]
        langle = common.compute_angle_between(ldirection, l_forces)
        rangle = common.compute_angle_between(rdirection, r_forces)
        lflag = torch.logical_and(lforce >= min_force, torch.rad2deg(langle) <= max_angle)
        rflag = torch.logical_and(rforce >= min_force, torch.rad2deg(rangle) <= max_angle)
        return torch.logical_and(lflag, rflag)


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
