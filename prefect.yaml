# Prefect deployments of the SECL pipeline. `make demo` creates the work pool and runs
# `prefect --no-prompt deploy --all` from this directory.
#
# The pull step resolves SECL_PROJECT_DIR from the WORKER's environment at run time (it is
# deliberately unset when deploying), so no machine's path is baked into the deployments and
# workers on other machines run from their own checkout.
name: secl
prefect-version: 3.9.4

build: null
push: null
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $SECL_PROJECT_DIR }}"

deployments:
  - name: loop
    description: SECL rounds on the deployed policy (deploy, measure, select boundary, collect, train OC-Adapter, EMA fuse, evaluate).
    entrypoint: flows/secl.py:secl
    parameters:
      profile: default
    work_pool:
      name: secl-process
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC
        active: true
    concurrency_limit:
      limit: 1
      collision_strategy: ENQUEUE

  - name: offline
    description: Pretrain W_base from expert demonstrations, evaluate it (round 0) and register it.
    entrypoint: flows/pretrain.py:pretrain
    parameters:
      profile: default
    work_pool:
      name: secl-process
    concurrency_limit:
      limit: 1
      collision_strategy: ENQUEUE

  - name: arms
    description: An ablation (Table 4) - arms x rounds of SECL, each arm its own lineage forked from W_base, resumable; then every arm's deployed version paired with W_base on held-out seeds.
    entrypoint: flows/ablation.py:ablation
    parameters:
      profile: default
      arms: [default, plain_lora, control, none]
      rounds: 3
    work_pool:
      name: secl-process
    concurrency_limit:
      limit: 1
      collision_strategy: ENQUEUE
