from envs import runtime as _runtime  # noqa: F401  (sets Vulkan/asset env before ManiSkill loads)
