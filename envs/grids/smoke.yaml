# A tiny grid for tests and CI: two cheap pick settings and one push setting.
name: smoke
defaults:
  episodes: 8
  seed: 0
  max_episode_steps: 50

settings:
  - name: pick_nominal
    family: pick_cube
  - name: pick_small_cube_disturbed
    family: pick_cube
    env_kwargs: {cube_half_size: 0.015}
    wrappers:
      - {name: action_disturbance, kwargs: {prob: 0.05, magnitude: 0.1}}
  - name: push_nominal
    family: push_cube
