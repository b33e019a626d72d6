"""Success rates with Wilson intervals, and the SECL boundary rule.

H_boundary = {h | tau_low <= SR(W_deploy, h) <= tau_high}, both edges inclusive (paper eq. 6).
"""
from __future__ import annotations

import math

from pydantic import BaseModel, Field

Z95 = 1.959963984540054


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95% by default)."""
    if n <= 0:
        raise ValueError(f"wilson: n must be > 0, got {n}")
    if not 0 <= successes <= n:
        raise ValueError(f"wilson: successes must be in [0, {n}], got {successes}")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)  # exact at the edges, not 1 - 1e-16
    return lo, hi


class Episode(BaseModel):
    """One evaluated episode: what a paired comparison joins on (setting, seed) and compares."""

    seed: int = Field(description="Env seed of the episode (its sampler seed derives from it).")
    success: bool = Field(description="The task succeeded at some step (success_once).")
    steps: int = Field(ge=0, description="Steps the episode ran.")
    reasoning: float = Field(0.0, ge=0, le=1, description="Share of the episode's policy calls with a non-Normal "
                             "status (on which the policy thought).")
    namespace: str = Field("", description="Seed namespace of the episode's env seed (`envs.seeds`: dev, "
                           "selection, test, ...); empty where not recorded.")


class SettingResult(BaseModel):
    """Outcome of evaluating one model in one setting."""

    setting: str = Field(description="Setting name.")
    successes: int = Field(ge=0, description="Episodes that succeeded (success_once).")
    episodes: int = Field(gt=0, description="Episodes run.")
    mean_steps: float = Field(0.0, ge=0, description="Mean episode length in steps.")
    seconds: float = Field(0.0, ge=0, description="Wall time of the evaluation.")
    reasoning_fraction: float = Field(0.0, ge=0, le=1, description="Share of policy calls on which the policy thought.")
    thoughts: list[str] = Field(default_factory=list, description="Thought log of the first episode (readable text).")
    outcomes: list[Episode] = Field(default_factory=list, description="Per-episode outcomes, in seed order "
                                    "(empty for results made without them).")

    @property
    def sr(self) -> float:
        return self.successes / self.episodes

    @property
    def ci(self) -> tuple[float, float]:
        return wilson(self.successes, self.episodes)

    def merged(self, more: SettingResult) -> SettingResult:
        """This result and `more` (further seeds of the same setting) as one result."""
        if more.setting != self.setting:
            raise ValueError(f"merged: settings differ, '{self.setting}' and '{more.setting}'")
        seen = {e.seed for e in self.outcomes}
        if any(e.seed in seen for e in more.outcomes):
            raise ValueError(f"merged: '{self.setting}' results share seeds; they must be disjoint")
        n = self.episodes + more.episodes
        return SettingResult(
            setting=self.setting, successes=self.successes + more.successes, episodes=n,
            mean_steps=(self.mean_steps * self.episodes + more.mean_steps * more.episodes) / n,
            seconds=self.seconds + more.seconds,
            reasoning_fraction=(self.reasoning_fraction * self.episodes + more.reasoning_fraction * more.episodes) / n,
            thoughts=self.thoughts or more.thoughts, outcomes=self.outcomes + more.outcomes)

    def describe(self) -> str:
        lo, hi = self.ci
        return f"{self.setting}: {self.sr:.2f} [{lo:.2f}, {hi:.2f}] (n={self.episodes})"


def in_band(sr: float, tau_low: float, tau_high: float) -> bool:
    """Whether a success rate lies in the boundary band [tau_low, tau_high] (both edges inclusive)."""
    return tau_low <= sr <= tau_high


def select_boundary(results: list[SettingResult], tau_low: float, tau_high: float) -> list[str]:
    """Names of the settings whose success rate lies in [tau_low, tau_high]."""
    if not (0 <= tau_low <= tau_high <= 1):
        raise ValueError(f"select_boundary: need 0 <= tau_low <= tau_high <= 1, got {tau_low}, {tau_high}")
    return [r.setting for r in results if in_band(r.sr, tau_low, tau_high)]
