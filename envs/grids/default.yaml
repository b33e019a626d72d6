# The default evaluation grid: every family's nominal task plus harder variants of it.
# Knobs: see envs/variants.py; wrappers: envs/wrappers.py. Inspect with `python -m envs list default`,
# measure the scripted expert with `python -m envs expert default`.
name: default
defaults:
  episodes: 30
  seed: 0
  max_episode_steps: 50

settings:
  # --- pick_cube --------------------------------------------------------------------------
  - name: pick_nominal
    family: pick_cube
  - name: pick_small_cube            # 3 cm cube: less room for grasp error
    family: pick_cube
    env_kwargs: {cube_half_size: 0.015}
  - name: pick_tight_goal            # 1 cm success radius instead of 2.5 cm
    family: pick_cube
    env_kwargs: {goal_thresh: 0.01}
  - name: pick_distractor            # a second (yellow) cube that must not be picked
    family: pick_cube
    env_kwargs: {distractor: true}
  - name: pick_wide_spawn_heavy      # cube and goal over +-20 cm, 10x denser cube
    family: pick_cube
    env_kwargs: {spawn_half_size: 0.2, cube_density: 10000.0}
  - name: pick_qpos_noise            # robot starts far from its rest pose
    family: pick_cube
    env_kwargs: {robot_init_qpos_noise: 0.2}
  - name: pick_disturbed             # Sentinel-VLA's execution disturbance
    family: pick_cube
    wrappers:
      - {name: action_disturbance, kwargs: {prob: 0.05, magnitude: 0.1}}
  - name: pick_large_cube_noisy      # 6 cm cube (barely fits the gripper) seen through noisy state
    family: pick_cube
    env_kwargs: {cube_half_size: 0.03}
    wrappers:
      - {name: observation_noise, kwargs: {std: 0.005}}

  # --- push_cube --------------------------------------------------------------------------
  - name: push_nominal
    family: push_cube
  - name: push_tight_goal            # 3 cm goal radius instead of 10 cm
    family: push_cube
    env_kwargs: {goal_radius: 0.03}
  - name: push_distractor_noisy
    family: push_cube
    env_kwargs: {distractor: true}
    wrappers:
      - {name: observation_noise, kwargs: {std: 0.01}}
  - name: push_wide_spawn_disturbed
    family: push_cube
    env_kwargs: {spawn_half_size: 0.2}
    wrappers:
      - {name: action_disturbance, kwargs: {prob: 0.2, magnitude: 0.3}}

  # --- pull_cube --------------------------------------------------------------------------
  - name: pull_nominal
    family: pull_cube
  - name: pull_tight_goal
    family: pull_cube
    env_kwargs: {goal_radius: 0.03}
  - name: pull_distractor_qpos_noise
    family: pull_cube
    env_kwargs: {distractor: true, robot_init_qpos_noise: 0.1}

  # --- stack_cube -------------------------------------------------------------------------
  - name: stack_nominal
    family: stack_cube
    max_episode_steps: 100
  - name: stack_small_cube
    family: stack_cube
    max_episode_steps: 100
    env_kwargs: {cube_half_size: 0.015}
  - name: stack_wide_spawn
    family: stack_cube
    max_episode_steps: 100
    env_kwargs: {spawn_half_size: 0.15}
  - name: stack_qpos_noise_disturbed
    family: stack_cube
    max_episode_steps: 100
    env_kwargs: {robot_init_qpos_noise: 0.1}
    wrappers:
      - {name: action_disturbance, kwargs: {prob: 0.05, magnitude: 0.1}}
