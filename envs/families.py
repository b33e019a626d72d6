"""Task families: the four tabletop tasks every setting is drawn from.

Dependency-free (no ManiSkill, no torch) so configuration code can use it cheaply.
"""
from __future__ import annotations

from typing import Literal, get_args

Family = Literal["pick_cube", "push_cube", "pull_cube", "stack_cube"]
FAMILIES: tuple[Family, ...] = get_args(Family)

INSTRUCTIONS: dict[Family, str] = {
    "pick_cube": "pick up the red cube and move it to the goal",
    "push_cube": "push the cube to the goal region",
    "pull_cube": "pull the cube back to the goal region",
    "stack_cube": "stack the red cube on top of the green cube",
}
"""The language instruction of each family (one per family, shared by all its settings)."""

SECL_ENV_IDS: dict[Family, str] = {
    "pick_cube": "SECL-PickCube-v1",
    "push_cube": "SECL-PushCube-v1",
    "pull_cube": "SECL-PullCube-v1",
    "stack_cube": "SECL-StackCube-v1",
}
"""The parameterised ManiSkill task (see `envs.variants`) a setting of each family uses by default."""
