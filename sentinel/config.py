"""One typed configuration tree for pretraining and the SECL loop.

Every stage reads its part of `LoopConfig` / `PretrainConfig`. Each field's default is the
`default` profile's value, written once, here; the other named profiles (`PROFILES`: `smoke`,
`paper`) are the fields they change. A run names a profile and, optionally, overrides:

    loop_config("default", {"secl.alpha": 0.3})       # every other field stays the profile's
    python -m sentinel.config show paper --set collect.budget=32
    python -m sentinel.config docs > docs/config.md    # every group and field, from the descriptions

Unknown profile names and keys suggest the nearest valid one (`sentinel/overrides.py`).
"""
from __future__ import annotations

import argparse
import difflib
import json
import os
import sys
import typing
from typing import Any, Literal, TypeVar, get_args

import yaml
from pydantic import BaseModel, ConfigDict, Field, model_validator

from envs import seeds
from envs.ecgen import ECGenConfig
from envs.families import Family
from sentinel import overrides as ov


def _work_dir() -> str:
    return os.environ.get("SECL_WORK_DIR", ".secl/work")


class _Cfg(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class PolicyConfig(_Cfg):
    """Shape of the compact Sentinel-style policy (encoder + flow-matching action expert)."""

    d_model: int = Field(128, gt=0, description="Width of the encoder transformer (stand-in for the VLM expert).")
    n_layers: int = Field(2, gt=0, description="Encoder transformer blocks.")
    n_heads: int = Field(4, gt=0, description="Attention heads per encoder block.")
    ff_mult: int = Field(2, gt=0, description="Feed-forward width multiplier of the encoder blocks.")
    state_tokens: int = Field(4, gt=0, description="The state vector is split into this many tokens.")
    expert_hidden: int = Field(256, gt=0, description="Hidden width of the flow-matching action expert.")
    expert_layers: int = Field(3, gt=0, description="Hidden layers of the action expert MLP.")
    chunk: int = Field(8, gt=0, description="Actions predicted per sample (action chunk, as in PI0).")
    execute: int = Field(4, gt=0, description="Actions of each chunk executed before re-planning.")
    flow_steps: int = Field(10, gt=0, description="Euler integration steps of the learned velocity field.")
    monitor: Literal["expert", "token"] = Field(
        "expert", description="'expert': the status monitor E_sm ([MONITOR] query cross-attending to the encoder's "
        "keys/values, MLP head). 'token': no E_sm, the encoder predicts the status as a token before its thought "
        "(the paper's 'w/o SM' ablation).")
    reasoning: Literal["on_demand", "never", "always"] = Field(
        "on_demand", description="Inference (Algorithm 1): 'on_demand' thinks only when the status is not Normal; "
        "'never' skips monitor and thoughts (base policy); 'always' thinks at every step (ECoT-style).")
    memory_len: int = Field(96, gt=0, description="Thought-memory tokens the encoder reads (longer memories are cut).")
    thought_len: int = Field(80, gt=0, description="Most tokens of one generated thought.")
    thought_rows: int = Field(32, gt=0, description="L_thought is averaged over at most this many thinking rows of "
                              "a batch, drawn at random (an unbiased estimate; thoughts repeat a lot, so a few rows "
                              "suffice).")
    reason_weight: float = Field(0.1, ge=0, description="lambda of L_DCoT = L_flow + lambda (L_thought + L_monitor).")

    @model_validator(mode="after")
    def _check(self) -> PolicyConfig:
        if self.execute > self.chunk:
            raise ValueError(f"policy.execute must be <= policy.chunk, got execute={self.execute}, chunk={self.chunk}")
        if self.d_model % self.n_heads:
            raise ValueError(f"policy.d_model must be divisible by n_heads, got {self.d_model} and {self.n_heads}")
        return self


class TrainConfig(_Cfg):
    """Optimisation of the policy (pretraining) or of an online adapter (SECL)."""

    steps: int = Field(3000, gt=0, description="Optimizer steps.")
    batch_size: int = Field(256, gt=0, description="Samples (state, action chunk) per step.")
    lr: float = Field(1e-3, gt=0, description="Peak learning rate (AdamW, cosine decay).")
    weight_decay: float = Field(1e-4, ge=0, description="AdamW weight decay.")
    seed: int = Field(0, ge=0, description="Seed of initialisation and batch sampling.")
    memory_groups: int | None = Field(16, gt=0, description="Draw each batch as this many groups of rows that share "
                                      "their thought memory (fewer encoder passes over memory prefixes; every row "
                                      "stays uniformly sampled). None: plain uniform batches.")
    log_every: int = Field(100, gt=0, description="Log losses to MLflow every this many steps.")


class AdapterTrainConfig(TrainConfig):
    """Optimisation of a round's online adapter (SECL): fewer steps and a lower rate than pretraining."""

    steps: int = Field(1500, gt=0, description="Optimizer steps.")
    lr: float = Field(5e-4, gt=0, description="Peak learning rate (AdamW, cosine decay).")
    balance: Literal["rows", "setting"] = Field(
        "rows", description="'rows': every training row equally likely. 'setting': every setting's rows drawn "
        "equally often (a setting, then one of its rows; memory groups off), so the settings that give many rows "
        "(the pick settings' many kept successes) do not crowd out the few (stacking's).")
    memory_lag: int = Field(
        0, ge=0, le=8, description="Rows with a lagging memory (`sentinel.data.lagged_memory_rows`): every row "
        "of a SECL rollout whose thought memory changed earlier in its episode also trains with the memory in "
        "effect before each of its last `memory_lag` changes (the same state, status and actions), so the action "
        "expert does what the success did when the reasoner has not yet moved on (W_base's stacking failures hover "
        "above cube B with 'now : move above cube b' in memory). 0: off.")
    context_anchor: float = Field(
        10.0, ge=0, description="With lora.scope 'all': weight of a penalty on how far each row's action context (what "
        "the action expert reads from the encoder) moves from the deployed model's, as a share of its mean square, so "
        "the reasoner losses of state-labelled rows (`collect.state_labels`) change the thoughts without moving the "
        "action expert's input under it. 0: off.")
    encoder_rows: int | None = Field(
        None, gt=0, description="With `context_anchor`: rows of each batch (spread evenly over it) that run through "
        "the trainable encoder (the reasoner's losses, the anchor and their flow loss); the batch's other rows train "
        "the action expert on their deployed contexts, cached once. Each step then costs about encoder_rows / "
        "batch_size of a full one (`python -m bench.train`). None: every row.")

    @model_validator(mode="after")
    def _encoder_rows(self) -> AdapterTrainConfig:
        if self.encoder_rows is not None and not self.context_anchor:
            raise ValueError(f"train.encoder_rows trains the other rows on the deployed model's cached action "
                             f"contexts, which only train.context_anchor computes; set context_anchor > 0, got "
                             f"encoder_rows={self.encoder_rows}, context_anchor={self.context_anchor}")
        if self.encoder_rows is not None and self.encoder_rows > self.batch_size:
            raise ValueError(f"train.encoder_rows must be at most train.batch_size ({self.batch_size}), got "
                             f"{self.encoder_rows}")
        return self


class LoraConfig(_Cfg):
    """LoRA adapter shape (PEFT) on the policy's linear layers."""

    r: int = Field(8, gt=0, description="Rank of each online adapter.")
    lora_alpha: float = Field(16.0, gt=0, description="LoRA scaling numerator (scaling = lora_alpha / r).")
    dropout: float = Field(0.0, ge=0, lt=1, description="LoRA dropout.")
    target_modules: list[str] = Field(
        default_factory=lambda: ["state_in", "qkv", "proj", "fc1", "fc2", "inp", "lin", "head"],
        description="Names (suffixes) of the nn.Linear layers that get adapters.",
    )
    scope: Literal["all", "action"] = Field(
        "all", description="'all': every target layer (encoder, monitor, thought head, action expert). 'action': "
        "only the action expert E_act's layers, so the status monitor and the thoughts stay exactly the deployed "
        "model's (needs collect.state_labels false: no labels to learn from), and training reads the frozen "
        "encoder's context once instead of at every step.")


class SECLConfig(_Cfg):
    """SECL's band, fusion and orthogonality (section 4.1; the paper's own values are the `paper` profile)."""

    tau_low: float = Field(0.2, ge=0, le=1, description="Lower edge of the boundary band (inclusive).")
    tau_high: float = Field(0.8, ge=0, le=1, description="Upper edge of the boundary band (inclusive).")
    alpha: float = Field(0.5, ge=0, le=1, description="EMA weight of the old offline adapter in fusion; the "
                         "online adapter enters with weight 1 - alpha.")
    fusion: Literal["ema", "residual"] = Field(
        "residual", description="'ema' (the paper): dW_offline <- alpha dW_offline + (1 - alpha) dW_online. "
        "'residual': "
        "dW_offline <- dW_offline + (1 - alpha) dW_online, so a round never shrinks what earlier rounds learned (the "
        "online adapter is trained on top of the whole offline one).")
    reasoner_alpha: float | None = Field(
        None, ge=0, le=1, description="`alpha` of the adapters outside the action expert (the encoder, the status "
        "monitor, the thought head; only `lora.scope` 'all' trains them). None: `alpha`, the same for every layer.")
    beta: float = Field(0.5, ge=0, description="Weight of the orthogonality penalty L_ortho.")
    rank_cap: int | None = Field(None, gt=0, description="Cap the fused offline adapter's rank by SVD (None: exact).")

    @model_validator(mode="after")
    def _band(self) -> SECLConfig:
        if self.tau_low > self.tau_high:
            raise ValueError(f"secl.tau_low must be <= secl.tau_high, got tau_low={self.tau_low}, "
                             f"tau_high={self.tau_high}")
        return self


class CollectConfig(_Cfg):
    """How successful rollouts are gathered in boundary settings."""

    strategy: Literal["successes", "multi_attempt", "advantage", "expert"] = Field(
        "multi_attempt",
        description="'successes': the paper's rule, every success in a boundary setting. 'multi_attempt': "
        "several attempts per initial state with a sampling temperature; keep successes only from starts "
        "whose outcome varies (the policy's own randomness decided them). 'advantage': the same attempts, but "
        "failures are kept too, each rollout with its advantage (success minus its start's success rate), and the "
        "adapter trains on FPO's clipped ratio objective (successes pulled in, failures pushed away; needs "
        "lora.scope 'action'). 'expert': the positive control, not "
        "the policy's own experience: `starts` EC-Gen episodes (scripted expert with injected errors and "
        "recoveries) in each boundary setting, their labelled memories as the rows' memories, through the same "
        "adapter, fusion, verdict and registration path.",
    )
    starts: int = Field(24, gt=0, description="Initial states (env seeds) tried per boundary setting.")
    attempts: int = Field(4, gt=0, description="Attempts per initial state ('multi_attempt').")
    temperature: float = Field(1.0, gt=0, description="Scale of the flow's initial noise while collecting.")
    flow_steps: int | None = Field(None, gt=0, le=100, description="Euler steps of the action expert while "
                                   "collecting (None: `rollout.flow_steps`, what the deployed model runs). Fewer "
                                   "steps sample closer to the flow's mean, so fewer starts vary across attempts.")
    budget: int = Field(64, gt=0, description="Most trajectories kept per boundary setting.")
    clip: float = Field(0.2, gt=0, lt=1, description="'advantage': PPO clip range of the ratio "
                        "exp(L_old - L_new) of each row's flow-matching loss (FPO).")
    draws: int = Field(4, gt=0, le=64, description="'advantage': (noise, time) draws per row, fixed for the whole "
                       "training, that estimate a row's flow-matching loss under the old and the new model.")
    fresh_starts: bool = Field(True, description="Each round collects on its own block of initial states "
                               "(`envs.seeds.collection_block`), so round k+1 learns from states round k "
                               "never saw. False: every round collects on the same starts (only a retry after a "
                               "rejected candidate moves on).")
    hindsight: int = Field(24, ge=0, description="Most failed attempts per boundary setting kept as successes for the "
                           "goal they reached (hindsight relabelling, `sentinel/hindsight.py`: the cube held in the "
                           "air or moved on the table; the goal in the state vector rewritten, the episode cut at the "
                           "first step the task's own success function holds there, checked on the recorded "
                           "simulator state), on top of the kept successes. 0: off. Not with 'advantage' or "
                           "'expert'.")
    hindsight_support: bool = Field(True, description="Relabel only to goals inside the setting's goal support "
                                    "(`envs/goals.py`: the box its goals are drawn from). False: any place the cube "
                                    "came to rest.")
    hindsight_placebo: bool = Field(False, description="A control: the relabelled failures keep their cut but get "
                                    "another relabelled episode's goal, one the task confirms they did not reach "
                                    "(same count, lengths and goal distribution; the goal unrelated to the actions).")
    reverse_starts: int = Field(0, ge=0, le=256, description="A reverse curriculum for long tasks: up to this many "
                                "points along the policy's own successful episodes of a boundary setting (at 75%, "
                                "50% and 25% of their steps), each the start of `attempts` more attempts (the "
                                "simulator state restored, the steps the episode had left); their successes are kept "
                                "where the outcome varies, as 'multi_attempt' keeps them. Only 'multi_attempt', only "
                                "in `branch_families`. 0: off.")
    branch_failures: int = Field(0, ge=0, le=256, description="Branches from the policy's own failures, for long "
                                 "tasks: up to this many failed attempts of a boundary setting are each replayed to "
                                 "`BRANCH_FRACTION` of the setting's step limit (the same simulator and controller "
                                 "state: its memory and status included) and continued `attempts` times with fresh "
                                 "sampler seeds; the successes are kept from the branch step on (the source failed "
                                 "from there, so every one is an outcome that varied). Only 'multi_attempt', only in "
                                 "`branch_families`. 0: off.")
    branch_families: list[Family] = Field(["stack_cube"], description="Families the reverse curriculum "
                                          "(`reverse_starts`) and the failure branches (`branch_failures`) apply to.")
    replay: int = Field(0, ge=0, le=256, description="Experience replay (`sentinel/secl/replay.py`): for each "
                        "setting an earlier promoted round of the lineage collected in and this round does not, up "
                        "to this many of its kept rollouts (from the newest such round) join the round's training "
                        "set. No episode is run for them. 0: off. Only 'successes' and 'multi_attempt'.")
    rehearse: int = Field(0, ge=0, le=256, description="Rehearsal against forgetting (`sentinel/secl/rehearse.py`): "
                          "this many episodes (one attempt per start, on the round's collection block) in each "
                          "setting the round measured at SR >= `gate.mastered` outside its boundary; their successes "
                          "join the round's training set. 0: off.")
    state_labels: bool = Field(True, description="Label the kept rollouts' statuses and thoughts from their states "
                               "(`envs/subtasks.py`: at each decision step, New-subtask with the subtask an expert "
                               "would be in where it is not the memory's), so their rows train the monitor and the "
                               "thought head, not only the action expert; for the families that have a state "
                               "labeller. How often a model's own memory names its state's subtask, and what that "
                               "would be worth: `python -m bench.reasoner`. Needs lora.scope 'all'.")
    reasoner_failures: int = Field(24, ge=0, le=256, description="With `state_labels`: up to this many failed "
                                   "attempts per boundary setting also join the training set, labelled from their "
                                   "states, for the reasoner alone (none of their actions imitated): the states where "
                                   "the policy's reasoner did not move on. 0: none.")
    rows: Literal["every_step", "decisions"] = Field(
        "decisions", description="Training rows from the kept rollouts. 'every_step': one row per env step with the "
        "next `chunk` executed actions (the paper's dataset; 3 rows in 4 splice actions of two sampled chunks). "
        "'decisions': one row per policy call, at the step it was made, with the `execute` actions of that one "
        "sample (the rest of the chunk masked).")


    @model_validator(mode="after")
    def _block(self) -> CollectConfig:
        if self.hindsight and self.strategy in ("advantage", "expert"):
            raise ValueError(f"collect.hindsight relabels the policy's own failures as successes; it needs strategy "
                             f"'successes' or 'multi_attempt', got strategy={self.strategy!r}, "
                             f"hindsight={self.hindsight} (set collect.hindsight to 0 for {self.strategy!r})")
        if self.reverse_starts and self.strategy != "multi_attempt":
            raise ValueError(f"collect.reverse_starts restarts the policy from points of its own successes, attempts "
                             f"times each; it needs strategy 'multi_attempt', got strategy={self.strategy!r}, "
                             f"reverse_starts={self.reverse_starts}")
        if self.branch_failures and self.strategy != "multi_attempt":
            raise ValueError(f"collect.branch_failures continues the policy's own failed attempts, attempts times "
                             f"each; it needs strategy 'multi_attempt', got strategy={self.strategy!r}, "
                             f"branch_failures={self.branch_failures}")
        if self.replay and self.strategy not in ("successes", "multi_attempt"):
            raise ValueError(f"collect.replay adds earlier rounds' kept successes to the training set; it needs "
                             f"strategy 'successes' or 'multi_attempt', got strategy={self.strategy!r}, "
                             f"replay={self.replay}")
        if self.rehearse and self.strategy not in ("successes", "multi_attempt"):
            raise ValueError(f"collect.rehearse adds the deployed model's successes in mastered settings to the "
                             f"training set; it needs strategy 'successes' or 'multi_attempt', got "
                             f"strategy={self.strategy!r}, rehearse={self.rehearse}")
        if self.reasoner_failures and not self.state_labels:
            raise ValueError(f"collect.reasoner_failures trains the reasoner on failures labelled from their states; "
                             f"it needs collect.state_labels true, got reasoner_failures={self.reasoner_failures}, "
                             f"state_labels=false")
        if self.state_labels and self.strategy in ("advantage", "expert"):
            raise ValueError(f"collect.state_labels labels the policy's own kept rollouts; it needs strategy "
                             f"'successes' or 'multi_attempt', got strategy={self.strategy!r} (with this strategy "
                             f"set collect.state_labels false and collect.reasoner_failures 0)")
        if self.hindsight_placebo and not self.hindsight:
            raise ValueError("collect.hindsight_placebo relabels the hindsight episodes with goals they did not reach; "
                             "it needs collect.hindsight > 0, got hindsight=0")
        if self.starts * self.attempts > seeds.COLLECT_BLOCK:
            raise ValueError(f"collect.starts x collect.attempts must be <= {seeds.COLLECT_BLOCK} (one block of "
                             f"collection seeds), got starts={self.starts}, attempts={self.attempts}")
        return self



class RolloutConfig(_Cfg):
    """How a worker runs the episodes of a setting (measure, collect, evaluate)."""

    envs_per_worker: int = Field(4, gt=0, le=64, description="CPU envs a worker steps side by side, their states "
                                 "stacked into one policy call (K). Outcomes do not depend on it (same seeds, same "
                                 "episodes). Chosen by `python -m bench.rollout --sweep`: K = 4 ran as fast as 8 and "
                                 "builds half the envs (once per setting and worker).")
    backend: Literal["auto", "cpu", "gpu"] = Field(
        "auto", description="'auto': with CUDA, all episodes of a setting run as one physx_cuda batch (one sampler "
        "seed per env); without it, K CPU envs. 'cpu' / 'gpu' force one.")
    precision: Literal["float64", "float32"] = Field(
        "float64", description="Inference precision. float64 keeps a row's actions independent of the batch it is "
        "in (float32 products differ in the last bits with the batch size); the policy is small enough that it "
        "costs little on a CPU.")
    fresh_scene: bool = Field(False, description="Rebuild the simulated scene at every reset (about 0.05 s "
                              "an episode on 2 CPU cores): each episode depends on its seed and the model only. Off, "
                              "a task's CPU envs are rebuilt at its first reset and then reused, so an episode also "
                              "depends on the task's earlier episodes on its env (CPU PhysX keeps solver state "
                              "across resets: about 1e-4 at the first contact, sometimes another outcome).")
    thought_reuse: bool = Field(False, description="Re-apply a row's last thought when its status repeats with the "
                                "memory unchanged, instead of generating it again (not Algorithm 1; fewer tokens).")
    flow_steps: int | None = Field(
        2, gt=0, le=100, description="Integration steps of the action expert's velocity field at inference (None: the "
        "checkpoint's `policy.flow_steps`, the 10 of training). 2 Euler steps: chosen by `python -m bench.solvers` on "
        "the dev seeds as the cheapest integration whose paired SR change against 10 steps has its 95% interval above "
        "-0.02 (docs/benchmarks.md).")
    solver: Literal["euler", "midpoint", "heun"] = Field(
        "euler", description="Integrator of the velocity field at inference: `euler` (what the flow is trained "
        "for), or the second-order `midpoint` / `heun` (two evaluations a step).")
    engine: Literal["eager", "compiled"] = Field(
        "eager", description="'compiled': action sampling and the token-by-token thought decoding run as fixed-shape "
        "torch.compile kernels (sentinel/engine.py; compiled once per worker process, the generated code cached on "
        "disk); the same function as 'eager' to float64 rounding. `bench.profile --engines eager,compiled` and "
        "`bench.latency` time both, `bench.solvers --variants euler:10,euler:10,euler:10@compiled` pairs their "
        "outcomes.")
    stale_errors: int = Field(0, ge=0, le=64, description="Clear a row's memory after this many policy calls in a "
                              "row whose status is Error and whose thought left the memory as it was (a reflection "
                              "that repeats itself); the next call re-plans from the Initial status. 0: off "
                              "(Algorithm 1). `SentinelController`, docs/concepts.md.")


class SelectionConfig(_Cfg):
    """How boundary settings are chosen from the deployed policy's success rates."""

    rule: Literal["fixed", "sequential"] = Field(
        "sequential", description="'sequential': its own episodes on the selection seed namespace, stopped per setting "
        "as soon as an SPRT decides below / inside / above the band (sentinel/sequential.py), so the verdict's "
        "held-out seeds never choose the boundary. 'fixed': from the round's fixed-budget measurement on the "
        "evaluation seeds (no new episodes, but the verdict then judges on the seeds that chose the boundary).")
    delta: float = Field(0.15, gt=0, lt=0.5, description="Half-width of the SPRT's indifference zone at each edge.")
    alpha: float = Field(0.05, gt=0, lt=0.5, description="Error rate of each one-sided SPRT.")
    fresh_starts: bool = Field(True, description="Each round's test runs on its own block of starts (`envs.seeds."
                               "selection_offset`: per replicate and round; a retry re-selects on its round's), so a "
                               "setting misclassified in one round is not misclassified again for the same starts. "
                               "Off: every round on the same starts, as before it (a mastered pull setting whose "
                               "first 8 selection starts held 3 hard ones was put in the boundary in 4 of 10 rounds "
                               "of a frontier run, and its collection then succeeded on 96 of 96 attempts).")
    max_boundary: int = Field(0, ge=0, le=1024, description="Most boundary settings one round trains on (the "
                              "frontier's admissions included): the never trained first, then the least recently "
                              "trained (ties in grid order); the rest wait for a later round. A round's cost follows "
                              "its boundary (collection, the verdict's extra episodes), so this bounds it on a grid "
                              "that keeps growing. 0: no cap. At least `frontier.min_settings`.")


class VerdictConfig(_Cfg):
    """The round's verdict: the candidate against the deployed model on identical held-out starts."""

    boundary_episodes: int = Field(60, gt=0, description="Evaluation episodes of each boundary setting, before and "
                                   "after (the others keep the grid's count): the episodes go where the round "
                                   "decides something. Seeds 0.. of the dev namespace (`envs.seeds`), which "
                                   "neither selection nor collection use.", le=seeds.MAX_EPISODES)
    boundary_pairs: int = Field(0, ge=0, le=seeds.MAX_EPISODES * 64, description="The boundary's pooled evaluation "
                                "episodes, before and after: each boundary setting gets ceil(boundary_pairs / "
                                "boundary size) of them, at most `boundary_episodes` and at least the grid's count, "
                                "so a boundary the frontier grew keeps the pooled verdict's pairs and does not make "
                                "the round's evaluation cost more (sentinel/secl/measure.py `boundary_budget`). "
                                "0: `boundary_episodes` each.")
    bootstrap: int = Field(10_000, gt=0, description="Resamples of the paired bootstrap interval.")


class GateConfig(_Cfg):
    """Promotion gate: the alias moves only if a sequential non-inferiority test says the candidate
    keeps what the deployed model mastered (sentinel/noninferiority.py: with these defaults a
    candidate with no true change is promoted at least 95% of the time and one that loses `delta`
    pooled is rejected at least 80% of the time, for pooled discordance up to 0.2), and the
    boundary passes `gate.boundary`."""

    enabled: bool = Field(True, description="Off: every finished round moves the alias (the paper's loop).")
    mastered: float = Field(0.8, ge=0, le=1, description="A setting is mastered when the deployed model's held-out "
                            "SR is at least this.")
    delta: float = Field(0.05, gt=0, lt=1, description="Pooled SR loss on the mastered settings the test must "
                         "catch (its H1; H0 is no change).")
    alpha: float = Field(0.03, gt=0, lt=0.5, description="Wald's nominal rate of rejecting a candidate with no "
                         "true change (the simulated rate stays under 5%).")
    beta: float = Field(0.2, gt=0, lt=0.5, description="Wald's nominal rate of promoting a candidate that loses "
                        "`delta`.")
    min_pairs: int = Field(90, ge=1, description="Pooled mastered pairs before the test's first look (the "
                           "evaluation's, topped up if fewer).")
    max_pairs: int = Field(720, ge=1, le=seeds.MAX_EPISODES, description="Cap on pooled mastered pairs; at it "
                           "the point estimate decides (reject below -cap_split x delta).")
    cap_split: float = Field(0.55, gt=0, lt=1, description="At the cap, reject iff the pooled change is below "
                             "-cap_split x delta.")
    batch: int = Field(8, ge=1, description="Episodes per mastered setting and model added at each look while the "
                       "test is undecided (the seeds right after the evaluation's).")
    boundary: Literal["none", "noninferior", "superior"] = Field(
        "noninferior", description="The boundary's requirement on its pooled paired 95% interval of the change: "
        "none; noninferior (lower end above -delta); superior (lower end above 0).")
    families: Literal["none", "harm"] = Field(
        "none", description="'harm': a candidate is also rejected when some task family's pooled paired change, over "
        "every setting of that family the round evaluated, has its (1 - family_alpha / F) interval wholly below 0 "
        "(Bonferroni over the F families evaluated; `sentinel.secl.gate.family_verdicts`): a round that buys one "
        "family's gain with another's loss is not promoted. Each round's per-family rows are logged either way "
        "(`gate/family/<family>/*`). A 10-round frontier run lowered stacking in 8 promoted rounds while pick gained, "
        "and lost most of it (`python -m bench.regate` replays the rule on a store's logged rounds).")
    family_alpha: float = Field(0.05, gt=0, lt=0.5, description="Family-wise error rate of `families: harm`: the "
                                "chance that a candidate with no true change in any family is rejected by it.")

    @model_validator(mode="after")
    def _pairs(self) -> GateConfig:
        if self.max_pairs < self.min_pairs:
            raise ValueError(f"gate.max_pairs ({self.max_pairs}) must be >= gate.min_pairs ({self.min_pairs})")
        return self


class RunnerConfig(_Cfg):
    """Where the measure/collect fan-out runs (Dask through prefect-dask)."""

    address: str | None = Field(None, description="Existing Dask scheduler (tcp://host:8786); None starts a local "
                                "cluster.")
    n_workers: int = Field(2, gt=0, description="Worker processes of the local cluster.")


class TrackingConfig(_Cfg):
    """MLflow tracking store and model registry names."""

    tracking_uri: str | None = Field(None, description="MLflow tracking URI; None uses MLFLOW_TRACKING_URI.")
    experiment: str = Field("secl", min_length=1, description="MLflow experiment holding every run.")
    model_name: str = Field("secl-policy", min_length=1, description="Registered model name.")
    alias: str = Field("deployed", min_length=1, description="Alias of the deployed version; moves when a round "
                       "finishes.")
    base_model: str | None = Field(None, description="A lineage with no version yet starts from the round-0 version "
                                   "(W_base) of this registered model: the arms of an ablation share one W_base and "
                                   "its "
                                   "round-0 matrix, and never touch that model's alias.")
    http_retries: int = Field(5, ge=0, le=10, description="Retries of a transient MLflow HTTP failure (408, 429, "
                              "5xx, refused connection), with exponential backoff; validation errors are not retried.")
    http_backoff_factor: int = Field(1, ge=0, description="Backoff factor of those retries (waits ~ factor * 2^k s).")
    http_timeout_s: int = Field(60, gt=0, description="Timeout of one MLflow HTTP request, in seconds.")


class TimeoutConfig(_Cfg):
    """Bounds on hung work. A timed-out task is retried once (a fresh attempt), then fails its round."""

    task_s: float = Field(1800, gt=0, description="Most seconds one measure / collect / EC-Gen task may run.")
    round_s: float = Field(4 * 3600, gt=0, description="Most seconds one SECL round (subflow) may run.")
    flow_s: float = Field(12 * 3600, gt=0, description="Most seconds the pretrain flow's stages (EC-Gen, training, "
                          "round-0 "
                          "evaluation) may run; a SECL flow run is bounded by rounds x round_s.")
    lock_s: float = Field(1800, gt=0, description="Most seconds to wait for the lineage's writer lock (registration "
                          "and alias moves) while another flow run holds it.")


class PretrainConfig(_Cfg):
    """Offline pretraining of W_base from EC-Gen error-recovery data (flow `pretrain`)."""

    profile: str = Field("default", description="Name of the profile this config came from.")
    grid: str = Field("default", description="Settings grid evaluated as round 0 (name or YAML path).")
    data_grid: str = Field("ecgen", description="Grid of the settings EC-Gen generates training data in.")
    data_settings: list[str] = Field(
        default_factory=list, description="Settings of data_grid to generate data in (empty: every setting).")
    episodes_per_setting: int = Field(125, gt=0, description="EC-Gen episode attempts per data setting "
                                      "(failed ones are skipped and counted).")
    ecgen: ECGenConfig = Field(default_factory=ECGenConfig, description="Error injection and labelling.")
    policy: PolicyConfig = Field(default_factory=PolicyConfig, description="Policy shape.")
    train: TrainConfig = Field(default_factory=TrainConfig, description="Optimisation.")
    runner: RunnerConfig = Field(default_factory=RunnerConfig, description="Fan-out of generation and evaluation.")
    rollout: RolloutConfig = Field(default_factory=RolloutConfig, description="Episodes per worker, batching.")
    tracking: TrackingConfig = Field(default_factory=TrackingConfig, description="MLflow names.")
    eval_episodes: int | None = Field(None, gt=0, le=seeds.MAX_EPISODES,
                                      description="Override every setting's episode count.")
    timeouts: TimeoutConfig = Field(default_factory=TimeoutConfig, description="Bounds on hung work.")
    work_dir: str = Field(default_factory=_work_dir, description="Where EC-Gen data and the base checkpoint are kept.")
    checkpoint: str | None = Field(None, description="Register this existing checkpoint directory (relative to the "
                                   "working directory) as W_base instead of generating data and training.")


class FrontierConfig(_Cfg):
    """New settings for a round whose boundary has run dry (`sentinel/secl/frontier.py`; the edit
    space is `envs/frontier.py`)."""

    min_settings: int = Field(0, ge=0, description="When the round's boundary has fewer settings than this, the "
                              "round proposes new settings (mastered ones one rung harder, those below the band one "
                              "rung easier) and screens them with the sequential boundary test on the frontier "
                              "seed namespace before collecting; those it puts inside the band join the grid and "
                              "the boundary. 0: off.")
    proposals: int = Field(8, gt=0, le=64, description="Most proposals screened in one round.")
    seed: int = Field(0, ge=0, lt=2**31, description="Seed of the proposals' order (with the round number).")
    held_out: int = Field(0, ge=0, le=64, description="Settings no round trains on or admits, drawn from the same "
                          "edit space by their own random stream (`held_out_seed`: chains of one to three edits of "
                          "grid settings), measured on the evaluation seeds first when the lineage has no "
                          "measurement of them yet (the deployed model: round 0 for a new lineage) and "
                          "after every `held_out_every`-th promoted round (the new model): does evolving on the "
                          "frontier carry over to settings it never saw? 0: none.")
    stall_rounds: int = Field(0, ge=0, le=16, description="A boundary setting trained in this many promoted rounds in "
                              "a row whose SR rose by less than `stall_gain` over them is parked: left out of the "
                              "boundary (and of the count `min_settings` is held to) for as many rounds, still "
                              "measured, so collection goes where the policy still learns. 0: never.")
    stall_gain: float = Field(0.05, ge=0, le=1, description="The SR rise over a streak of `stall_rounds` trained "
                              "rounds below which its setting is parked.")
    held_out_every: int = Field(2, gt=0, description="Rounds between two measurements of the held-out settings.")
    held_out_seed: int = Field(1, ge=0, lt=2**31, description="Seed of the held-out settings' draw.")


class ScheduleConfig(_Cfg):
    """Which settings a round measures (`sentinel/secl/schedule.py`): all of them, or, on a grid the
    frontier keeps growing, the ones near the band plus a rotating sample of the rest."""

    rotate: int = Field(0, ge=0, le=256, description="0: every round measures every setting. R > 0: a round "
                        "measures the watched settings (never measured, last SR within `margin` of the band, or "
                        "flagged) and the R least recently measured of the rest, so its cost stays bounded however "
                        "far the grid grows; each of the rest is measured at least every ceil(rest / R) rounds.")
    full_every: int = Field(0, ge=0, description="With `rotate` > 0: every round that is a multiple of this measures "
                            "every setting. 0: never.")
    margin: float = Field(0.1, ge=0, le=0.5, description="A setting whose last SR lies within this of "
                          "[tau_low, tau_high] is watched: measured every round.")
    flag_drop: float = Field(0.1, gt=0, le=1, description="A setting whose last SR is at least this far below the mean "
                             "of its `reference` measurements before is flagged (forgetting): watched, so measured "
                             "every round until it recovers.")
    reference: int = Field(3, gt=0, le=64, description="Earlier measurements a setting's last SR is compared with "
                           "(their mean) to flag a drop.")
    max_measured: int = Field(0, ge=0, le=1024, description="With `rotate` > 0: most settings one round measures "
                              "(the R rotated, then the watched: flagged, never measured, then the near-band ones "
                              "least recently measured first). The frontier admits settings near the band, so "
                              "without a cap the watched set grows with the grid. 0: no cap. Must exceed `rotate`.")

    @model_validator(mode="after")
    def _cap_above_rotation(self):
        if self.max_measured and self.max_measured <= self.rotate:
            raise ValueError(f"schedule.max_measured ({self.max_measured}) must exceed schedule.rotate "
                             f"({self.rotate}), or be 0 (no cap)")
        return self


class LoopConfig(_Cfg):
    """One run of the SECL loop (flow `secl`, deployment `loop`)."""

    profile: str = Field("default", description="Name of the profile this config came from.")
    variant: str = Field("main", min_length=1, description="Name of this lineage's arm (tag `secl.variant` on every "
                         "run and version): one registered model per variant, so arms compare side by side.")
    grid: str = Field("default", description="Settings grid (name or YAML path).")
    rounds: int = Field(1, gt=0, description="SECL rounds in this flow run: with `retries` 0, rounds tried (a "
                        "rejected one among them); with `retries` > 0, rounds promoted.")
    retries: int = Field(0, ge=0, lt=seeds.ATTEMPTS, description="Rejected candidates retried per round. 0: a round "
                         "the gate rejects counts as one of `rounds` (the next one starts again from the deployed "
                         "version, on new collection seeds). r > 0: `rounds` counts promoted rounds; a rejected "
                         "round is tried again on its next collection block, up to r times, and a round rejected "
                         "r + 1 times ends the flow run ('gave up'), so arms compare at equal learning rounds.")
    replicate: int = Field(0, ge=0, lt=seeds.REPLICATES, description="Replicate of the arm: its own collection seed "
                           "blocks and adapter training seed (`envs.seeds`), from the same W_base; 0 is the "
                           "arm as it always ran.")
    eval_episodes: int | None = Field(None, gt=0, le=seeds.MAX_EPISODES,
                                      description="Override every setting's episode count.")
    # The default learning step (relabelled failures, kept rollouts and 24 failures per setting labelled from
    # their states for the reasoner, adapters on every layer with the action context anchored, one row per policy
    # call, residual fusion with alpha 0.5) was chosen by `python -m bench.secl` on the dev and confirm blocks
    # (docs/results.md, the `reasoner` arm); the paper's values are the `paper` profile.
    secl: SECLConfig = Field(default_factory=SECLConfig, description="Boundary band, EMA and orthogonality.")
    selection: SelectionConfig = Field(default_factory=SelectionConfig, description="Boundary selection rule.")
    verdict: VerdictConfig = Field(default_factory=VerdictConfig, description="Paired held-out evaluation.")
    gate: GateConfig = Field(default_factory=GateConfig, description="Promotion gate.")
    rollout: RolloutConfig = Field(default_factory=RolloutConfig, description="Episodes per worker, batching.")
    collect: CollectConfig = Field(default_factory=CollectConfig, description="Boundary rollout collection.")
    frontier: FrontierConfig = Field(default_factory=FrontierConfig, description="New settings when the boundary "
                                     "runs dry.")
    schedule: ScheduleConfig = Field(default_factory=ScheduleConfig, description="Which settings a round "
                                     "measures.")
    lora: LoraConfig = Field(default_factory=LoraConfig, description="Online adapter shape.")
    train: AdapterTrainConfig = Field(default_factory=AdapterTrainConfig, description="Online adapter training.")
    evaluate_online: bool = Field(
        True, description="Also measure W_deploy + Delta W_online (before EMA fusion) on the boundary settings, "
        "to tell what the round's training learned apart from what the fusion kept (logged as online_sr/*).")
    videos: bool = Field(True, description="Record the first held-out episode of each boundary setting before "
                         "and after the round as MP4s (`videos/` of the round run, shown in the report).")
    runner: RunnerConfig = Field(default_factory=RunnerConfig, description="Fan-out of measure/collect.")
    tracking: TrackingConfig = Field(default_factory=TrackingConfig, description="MLflow names.")
    timeouts: TimeoutConfig = Field(default_factory=TimeoutConfig, description="Bounds on hung work.")
    grid_change: Literal["refuse", "record"] = Field(
        "refuse", description="When the grid's settings differ from the deployed lineage's matrix: 'refuse' stops "
        "before any compute (use another tracking.model_name for a separate lineage); 'record' goes on, adds new "
        "settings as matrix columns, leaves dropped ones empty for this round and tags the round 'secl.grid_change'.")
    work_dir: str = Field(default_factory=_work_dir, description="Where datasets, adapters and candidate checkpoints "
                          "are kept "
                          "(relative to the working directory); cached task results point into it.")

    @model_validator(mode="after")
    def _advantage_scope(self) -> LoopConfig:
        if self.collect.strategy == "advantage" and self.lora.scope != "action":
            raise ValueError(f"collect.strategy 'advantage' trains the action expert on frozen contexts and needs "
                             f"lora.scope 'action' (and so collect.state_labels false, collect.reasoner_failures 0, "
                             f"train.context_anchor 0), got lora.scope={self.lora.scope!r}")
        if self.collect.state_labels and self.lora.scope != "all":
            raise ValueError(f"collect.state_labels trains the monitor and the thought head, which lora.scope 'action' "
                             f"leaves frozen; it needs lora.scope 'all', got lora.scope={self.lora.scope!r} (for "
                             f"adapters on the action expert alone set collect.state_labels false, "
                             f"collect.reasoner_failures 0 and train.context_anchor 0: the `action_only` arm)")
        if self.train.context_anchor and self.lora.scope != "all":
            raise ValueError(f"train.context_anchor keeps the encoder's action context in place while it trains; with "
                             f"lora.scope={self.lora.scope!r} the encoder does not train (set it to 0, or lora.scope "
                             f"'all'), got context_anchor={self.train.context_anchor}")
        if self.secl.reasoner_alpha is not None and self.lora.scope != "all":
            raise ValueError(f"secl.reasoner_alpha fuses the adapters outside the action expert, which "
                             f"lora.scope={self.lora.scope!r} does not train; set lora.scope 'all' or leave it None, "
                             f"got reasoner_alpha={self.secl.reasoner_alpha}")
        if self.selection.max_boundary and self.selection.max_boundary < self.frontier.min_settings:
            raise ValueError(f"selection.max_boundary ({self.selection.max_boundary}) must be at least "
                             f"frontier.min_settings ({self.frontier.min_settings}), or 0 (no cap)")
        return self


# Small checkpoint committed for tests and `make demo PROFILE=smoke` (regenerate: `make checkpoint`).
SMOKE_CHECKPOINT = "tests/data/smoke_policy"

ProfileName = Literal["smoke", "default", "paper", "frontier"]
"""The named profiles, as a type: the flows' `profile` parameter (the Prefect server validates it)."""

# The default's state labels off: a round learns from the policy's own statuses and thoughts (the `paper`
# profile; the `control`, `advantage` and `action_only` arms of flows/ablation.py).
NO_STATE_LABELS: dict[str, Any] = {"collect.state_labels": False, "collect.reasoner_failures": 0}

# The paper's SECL (section 4.1): every success in a boundary setting, adapters on every layer, one row
# per env step, EMA fusion with alpha 0.9, beta 0.5. Also the `paper` arm of an ablation (flows/ablation.py).
PAPER_ALGORITHM: dict[str, Any] = {
    "secl.alpha": 0.9, "secl.fusion": "ema", "secl.beta": 0.5, "secl.tau_low": 0.2, "secl.tau_high": 0.8,
    "collect.strategy": "successes", "collect.starts": 96, "collect.attempts": 1, "collect.budget": 64,
    "collect.hindsight": 0, "collect.rows": "every_step", **NO_STATE_LABELS,
    "lora.scope": "all", "train.context_anchor": 0.0,
}

# Each profile: the fields it changes, for the loop (flow `secl`) and for pretraining (flow `pretrain`).
# `default` is the fields' own defaults.
PROFILES: dict[str, dict[str, dict[str, Any]]] = {
    "default": {"loop": {}, "pretrain": {}},
    "smoke": {  # the tiny grid and budgets the tests and CI run; a wide band makes every stage run
        "loop": {
            "grid": "smoke", "rounds": 1, "eval_episodes": 6,
            "secl.tau_low": 0.0, "secl.tau_high": 1.0, "secl.alpha": 0.9, "secl.fusion": "ema",
            "verdict.boundary_episodes": 8, "verdict.bootstrap": 2000,
            "gate.boundary": "none",  # 24 boundary pairs of a 20-step adapter: an interval too wide to hold a round to
            "collect.strategy": "successes", "collect.starts": 4, "collect.attempts": 2, "collect.budget": 8,
            "collect.hindsight": 0, "collect.rows": "every_step",
            "train.steps": 20, "train.batch_size": 64, "train.log_every": 5,
            "tracking.model_name": "secl-policy-smoke", "tracking.experiment": "secl-smoke",
        },
        "pretrain": {
            "grid": "smoke", "data_settings": ["pick_distractor"], "episodes_per_setting": 4, "eval_episodes": 6,
            "checkpoint": SMOKE_CHECKPOINT, "train.steps": 30, "train.batch_size": 64, "train.log_every": 10,
            "tracking.model_name": "secl-policy-smoke", "tracking.experiment": "secl-smoke",
        },
    },
    "frontier": {  # a nightly loop that does not run dry: its own lineage from the default W_base; the grid
        # grows at the boundary's edges (frontier.min_settings), held-out settings measure generalisation, and a
        # round measures the settings near the band plus a rotating sample of the rest (schedule.rotate)
        "loop": {"variant": "frontier", "frontier.min_settings": 9, "frontier.held_out": 8, "frontier.stall_rounds": 2,
                 "schedule.rotate": 6, "schedule.max_measured": 20, "selection.max_boundary": 9,
                 "collect.replay": 16,  # every setting trained before stays in the training set (bench.forgetting)
                 "verdict.boundary_pairs": 360,  # a grown boundary's verdict costs no more (bench.grown)
                 "gate.families": "harm",  # ten rounds promoted stacking's loss under pick's gain (bench.regate)
                 "tracking.model_name": "secl-policy-frontier", "tracking.base_model": "secl-policy"},
        "pretrain": {},
    },
    "paper": {  # its own lineage from the default W_base
        "loop": {"variant": "paper", **PAPER_ALGORITHM,
                 "tracking.model_name": "secl-policy-paper", "tracking.base_model": "secl-policy"},
        "pretrain": {},
    },
}

C = TypeVar("C", LoopConfig, PretrainConfig)


def profile_names() -> list[str]:
    return sorted(PROFILES)


def _lookup(name: str) -> dict[str, dict[str, Any]]:
    if name not in PROFILES:
        near = difflib.get_close_matches(name, PROFILES, n=1)
        hint = f"; did you mean '{near[0]}'?" if near else ""
        raise ValueError(f"profile: unknown profile '{name}'{hint} (known: {', '.join(profile_names())})")
    return PROFILES[name]


def _build(kind: type[C], part: str, profile: str, overrides: ov.Overrides) -> C:
    changes = ov.as_mapping(overrides)
    if "profile" in changes:
        raise ValueError(f"overrides: 'profile' is not a field to override (got {changes['profile']!r}); "
                         f"name the profile itself")
    named = ov.apply(kind(), {**_lookup(profile)[part], "profile": profile})
    return ov.apply(named, changes)


def loop_config(profile: str = "default", overrides: ov.Overrides = None) -> LoopConfig:
    """The named profile's loop config with `overrides` (dotted keys or `KEY=VALUE` strings) changed."""
    return _build(LoopConfig, "loop", profile, overrides)


def pretrain_config(profile: str = "default", overrides: ov.Overrides = None) -> PretrainConfig:
    """The named profile's pretraining config with `overrides` changed."""
    return _build(PretrainConfig, "pretrain", profile, overrides)


def markdown(model: type[BaseModel] = LoopConfig, title: str = "") -> str:
    """Every group and field of a config tree with its type, default and description (docs/config.md)."""
    def rows(m: type[BaseModel], prefix: str) -> list[str]:
        out = []
        for name, info in m.model_fields.items():
            sub = ov.model_of(info.annotation)
            if sub is not None:
                continue
            if info.default_factory is _work_dir:  # read from the environment at run time
                default = "`$SECL_WORK_DIR` or `.secl/work`"
            else:
                default = f"`{json.dumps(info.get_default(call_default_factory=True), default=str)}`"
            ann = info.annotation
            if typing.get_origin(ann) is Literal:
                kind = " \\| ".join(f'"{a}"' for a in get_args(ann))
            else:
                kind = (getattr(ann, "__name__", None) or str(ann).replace("typing.", "")).replace("|", "\\|")
            desc = (info.description or "").replace("|", "\\|").replace("\n", " ")
            out.append(f"| `{prefix}{name}` | {kind} | {default} | {desc} |")
        return out
    def groups(m: type[BaseModel], prefix: str) -> list[tuple[str, type[BaseModel]]]:
        out = []
        for name, info in m.model_fields.items():
            sub = ov.model_of(info.annotation)
            if sub is not None:
                out.append((prefix + name, sub))
                out += groups(sub, f"{prefix}{name}.")
        return out
    head = ["| field | type | default | description |", "|---|---|---|---|"]
    text = [f"## {title or model.__name__}", "", (model.__doc__ or "").strip(), "", *head, *rows(model, "")]
    for name, sub in groups(model, ""):
        text += ["", f"### `{name}.*`: {sub.__name__}", "", (sub.__doc__ or "").strip(), "", *head,
                 *rows(sub, name + ".")]
    return "\n".join(text) + "\n"


def docs() -> str:
    """docs/config.md: the profiles and every field of both config trees."""
    lines = ["# Configuration", "",
             "Generated by `python -m sentinel.config docs > docs/config.md` from the `Field` descriptions in",
             "`sentinel/config.py` (a test checks it is current). Defaults are the `default` profile's values;",
             "the other profiles change these fields:", ""]
    for name in profile_names():
        for part in ("loop", "pretrain"):
            changes = ov.flat(PROFILES[name][part], LoopConfig if part == "loop" else PretrainConfig)
            shown = ", ".join(f"`{k}={json.dumps(v)}`" for k, v in changes.items()) or "(none)"
            lines.append(f"- `{name}` ({part}): {shown}")
    lines += ["", "Override any field on the command line (`--set secl.alpha=0.3`), in Python",
              "(`loop_config(\"default\", {\"secl.alpha\": 0.3})`) or through Prefect",
              "(`prefect deployment run secl/loop -p overrides='{\"secl.alpha\": 0.3}'`).", ""]
    return "\n".join(lines) + "\n" + markdown(LoopConfig, "LoopConfig (flow `secl`, deployment `loop`)") + "\n" + \
        markdown(PretrainConfig, "PretrainConfig (flow `pretrain`, deployment `offline`)")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m sentinel.config", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    show = sub.add_parser("show", help="print a profile's complete config, with overrides")
    show.add_argument("profile", nargs="?", default="default", choices=profile_names())
    show.add_argument("--pretrain", action="store_true", help="the pretraining config instead of the loop's")
    show.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    sub.add_parser("docs", help="print docs/config.md")
    args = p.parse_args(argv)
    if args.cmd == "docs":
        sys.stdout.write(docs())
        return
    build = pretrain_config if args.pretrain else loop_config
    try:
        cfg = build(args.profile, args.overrides)
    except ValueError as e:
        p.exit(2, f"error: {e}\n")
    sys.stdout.write(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))


if __name__ == "__main__":
    main()
