# Source settings of EC-Gen pretraining data (envs/ecgen_data.py): every family's nominal task,
# plus pick/push/pull with a distractor cube so semantic errors (going to the wrong cube) exist.
# Seeds start at 7000, apart from the default grid's evaluation seeds (0..); EC-Gen itself draws
# its scenes from setting.seed + 2,000,000 + ... (envs.ecgen_data.ECGEN_SEED_OFFSET).
# Error episodes run longer than clean ones (error hold, transition, retry): time limits are raised.
# Generate with `python -m envs ecgen --grid ecgen --episodes 40 --out DIR`.
name: ecgen
defaults:
  episodes: 20
  seed: 7000
  max_episode_steps: 100

settings:
  - name: pick_nominal
    family: pick_cube
  - name: push_nominal
    family: push_cube
  - name: pull_nominal
    family: pull_cube
  - name: stack_nominal
    family: stack_cube
    max_episode_steps: 150
  - name: pick_distractor
    family: pick_cube
    env_kwargs: {distractor: true}
  - name: push_distractor
    family: push_cube
    env_kwargs: {distractor: true}
  - name: pull_distractor
    family: pull_cube
    env_kwargs: {distractor: true}
