"""Sentinel inference (paper Algorithm 1) as an env controller: monitor -> think if needed -> act.

At each policy call (every `execute` env steps, when the executed part of the last action chunk
is used up) and for each env row:

1. K_t, V_t <- E_vlm(state, instruction, M_{t-1})          (prefix k/v cached per memory)
2. S_t <- E_sm([MONITOR], K_t, V_t)                        ('token' monitor: the encoder's token)
3. S_t = Initial / New-subtask / Error: generate a thought token by token, M_t = apply_thought,
   re-encode with M_t;  S_t = Normal: M_t = M_{t-1}, no tokens generated
4. A_t <- E_act(state, instruction, S_t, M_t): an action chunk, `execute` of it run

`reasoning='never'` skips 2-3 (base policy, empty memory); `'always'` calls the policy at every
env step and thinks every time (ECoT-style): on Normal it regenerates the task plan without
applying it (the cost of re-reasoning, memory kept). Every thought is kept in `log` as
readable text; `step_status` / `step_memory` give, per env step, what the executed action was
conditioned on (the SECL collect stage stores them with the rollout).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from envs.thoughts import INITIAL, NORMAL, STATUSES, Memory, apply_thought
from sentinel.config import PolicyConfig
from sentinel.attention import Prefix
from sentinel.policy import SentinelPolicy, core_policy


@dataclass(frozen=True)
class ThoughtRecord:
    step: int
    env: int
    status: str
    thought: str
    memory: str

    def line(self) -> str:
        return f"step {self.step:3d} [{self.status}] {self.thought}"


class SentinelController:
    """Steps a Sentinel policy in an env; seeded per episode (`reset(seed)`): same model, env
    seed and sampler seed -> same actions and thoughts."""

    def __init__(self, policy: nn.Module, cfg: PolicyConfig, instruction: str, temperature: float = 1.0,
                 reasoning: str | None = None):
        self.policy: SentinelPolicy = core_policy(policy)
        self.cfg, self.temperature = cfg, temperature
        self.reasoning = reasoning or cfg.reasoning
        if self.reasoning not in ("on_demand", "never", "always"):
            raise ValueError(f"reasoning must be 'on_demand', 'never' or 'always', got {self.reasoning!r}")
        self.instr = self.policy.tokenizer.batch([instruction])
        self.generator = torch.Generator()
        self._prefix_cache: dict[str, list[Prefix]] = {}
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.queue: list[torch.Tensor] = []
        self.generator.manual_seed(seed)
        self.memories: list[Memory] = []
        self.t = 0
        self.log: list[ThoughtRecord] = []
        self.calls = self.reasoning_calls = self.thought_tokens = 0
        self._status = torch.zeros(0, dtype=torch.long)

    # per env step, what the executed action was conditioned on
    @property
    def step_status(self) -> list[int]:
        return [int(s) for s in self._status]

    @property
    def step_memory(self) -> list[str]:
        return [m.render() for m in self.memories]

    def act(self, state: torch.Tensor) -> torch.Tensor:
        """state (N, 32) -> action (N, 4)."""
        if not self.memories:
            self.memories = [Memory() for _ in range(state.shape[0])]
        if not self.queue or self.reasoning == "always":
            with torch.inference_mode():
                chunk = self.call(state.float())
            self.queue = list(chunk[:, : self.cfg.execute].unbind(1))
        self.t += 1
        return self.queue.pop(0)

    def _prefix(self, memory: Memory) -> list[Prefix]:
        text = memory.render()
        if text not in self._prefix_cache:
            if len(self._prefix_cache) > 256:
                self._prefix_cache.clear()
            mem = self.policy.tokenizer.fixed(text, self.cfg.memory_len)[None]
            self._prefix_cache[text] = self.policy.encoder.prefix(self.policy.prefix_tokens(self.instr, mem))
        return self._prefix_cache[text]

    def _encode(self, state: torch.Tensor):
        texts = [m.render() for m in self.memories]
        uniq = list(dict.fromkeys(texts))
        per = [self._prefix(self.memories[texts.index(u)]) for u in uniq]
        prefix_kv = per[0] if len(per) == 1 else [
            Prefix(*(torch.cat([getattr(p[layer], f) for p in per]) for f in ("k", "v", "pad")))
            for layer in range(len(per[0]))]
        inverse = torch.tensor([uniq.index(t) for t in texts])
        return self.policy.encode_with(state, prefix_kv, inverse)

    def call(self, state: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        n = state.shape[0]
        feats, context = self._encode(state)
        if self.reasoning == "never":
            status = torch.full((n,), NORMAL, dtype=torch.long)
        else:
            status = self.policy.status_logits(context).argmax(-1)
        think = status != NORMAL if self.reasoning == "on_demand" else torch.full((n,), self.reasoning == "always")
        if bool(think.any()):
            rows = think.nonzero().flatten()
            # 'always' on a Normal step: re-reason from scratch (the plan), memory kept
            gen_status = torch.where(status[rows] == NORMAL, torch.full_like(status[rows], INITIAL), status[rows])
            ids = self.policy.generate_thought([c.rows(rows) for c in context], gen_status)
            self.reasoning_calls += 1
            for r, tok in zip(rows.tolist(), ids):
                text = self.policy.tokenizer.decode(tok)
                self.thought_tokens += len(tok) + 1
                if int(status[r]) != NORMAL:
                    self.memories[r] = apply_thought(self.memories[r], int(status[r]), text)
                self.log.append(ThoughtRecord(self.t, r, STATUSES[int(status[r])], text, self.memories[r].render()))
            if bool((status[rows] != NORMAL).any()):
                feats, _ = self._encode(state)
        self._status = status
        return self.policy.sample_actions(self.policy.act_context(feats, status), self.generator, self.temperature)
