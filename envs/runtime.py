"""Process-wide settings that must be in place before ManiSkill/SAPIEN are imported.

SAPIEN needs a Vulkan device even for state-only simulation; on machines without a GPU the
Mesa CPU driver (lavapipe) serves. ManiSkill prompts on stdin for assets it does not ship,
which hangs non-interactive runs. Importing this module first fixes both, without
overriding anything the user has set.
"""
from __future__ import annotations

import os

LAVAPIPE_ICD = "/usr/share/vulkan/icd.d/lvp_icd.json"


def configure() -> None:
    os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
    if "VK_ICD_FILENAMES" not in os.environ and os.path.exists(LAVAPIPE_ICD) and not _has_nvidia():
        os.environ["VK_ICD_FILENAMES"] = LAVAPIPE_ICD


def _has_nvidia() -> bool:
    return os.path.exists("/dev/nvidia0")


configure()
