"""The promotion gate's test: does the candidate keep what the deployed model mastered?

Data. Pairs (deployed, candidate) of episodes on identical starts (setting, seed), pooled over the
settings the deployed model had mastered. A pair is a loss (deployed succeeded, candidate
failed), a win (the reverse) or a tie. The pooled paired change is D = P(win) - P(loss); the
discordance q = P(win) + P(loss) is a nuisance (the per-pair variance is q - D^2).

Test. A truncated sequential probability ratio test of H0: D = 0 (no change: promote) against
H1: D = -delta (the candidate loses `delta`, default 5 points: reject), on the normal
approximation of the mean pair difference with its variance estimated from the pairs so far,
s2 = (wins + losses + 1) / (n + 2) (the discordance with one pseudo-discordance, so that a first
look with no disagreement still has a finite likelihood ratio):

    llr = -(n delta / s2) (D_hat + delta / 2)

llr >= log((1 - beta) / alpha) rejects, llr <= log(beta / (1 - alpha)) promotes, anything between
asks for another batch of pairs. Nothing is decided before `min_pairs`; what the cap
(`max_pairs`) leaves open the point estimate decides: reject iff D_hat < -cap_split x delta.

What is promised, and where it is checked. With the defaults (delta 0.05, Wald's nominal alpha
0.03 and beta 0.20, first look at 90 pairs, cap 720, cap_split 0.55), for every pooled discordance
q up to `Q_MAX` = 0.2 and looks every 3 to 96 pairs (the pipeline's step is the mastered settings
x the batch of episodes per look): a candidate with no true change is promoted at least 95% of
the time, and one that truly loses 5 points pooled is rejected at least 80% of the time.
`operating_characteristic` simulates both (seeded, vectorised); tests/test_noninferiority.py
asserts them in `make test`. Wald's bounds alone do not give these rates (the variance is
estimated and the test is truncated), hence the nominal alpha below 5% and the simulation.
Beyond Q_MAX the cap binds more often and the promotion rate drops below 95% (0.94 at q = 0.25, 0.92 at 0.3);
the decision says when the cap decided (`Decision.capped`). Mean pairs used with no true change
(steps 3 to 96): 117-155 at q = 0.05, 159-221 at 0.1, 250-331 at 0.2; the pipeline adds them only
when the first look (the round's evaluation) leaves the question open. The full table:
`python -m bench.gate` (docs/benchmarks.md). Pairs are pooled over the mastered settings
in equal numbers per setting; the simulation draws them i.i.d. at the pooled rates, which
stratification only makes less variable.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

Outcome = Literal["promote", "reject"]
Q_MAX = 0.2  # the largest pooled discordance at which the defaults keep both promised rates (module docstring)


@dataclass(frozen=True)
class Decision:
    outcome: Outcome | None   # None: undecided, run another batch of pairs
    n: int                    # pairs the decision rests on
    wins: int
    losses: int
    llr: float
    capped: bool              # decided by the midpoint rule at max_pairs

    @property
    def diff(self) -> float:
        return (self.wins - self.losses) / self.n if self.n else 0.0

    def as_dict(self) -> dict:
        return {"outcome": self.outcome, "n": self.n, "wins": self.wins, "losses": self.losses,
                "llr": self.llr, "capped": self.capped, "diff": self.diff}


@dataclass(frozen=True)
class NonInferiorityRule:
    """The sequential gate test and its settings (see the module docstring)."""

    delta: float = 0.05
    """The pooled SR loss the test must catch (H1: D = -delta)."""
    alpha: float = 0.03
    """Wald's nominal probability of rejecting a candidate with no true change (below the promised
    5%: the estimated variance and the cap cost the difference)."""
    beta: float = 0.20
    """Probability of promoting a candidate that truly loses delta."""
    min_pairs: int = 90
    """Pairs before the first look."""
    max_pairs: int = 720
    """Cap: at it the point estimate decides."""
    cap_split: float = 0.55
    """At the cap, reject iff the pooled change is below -cap_split x delta (0.5 would be the midpoint)."""

    def __post_init__(self) -> None:
        for name, value, low, high in (("delta", self.delta, 0, 1), ("alpha", self.alpha, 0, 0.5),
                                       ("beta", self.beta, 0, 0.5)):
            if not low < value < high:
                raise ValueError(f"noninferiority: {name} must be in ({low}, {high}), got {value}")
        if self.min_pairs < 1:
            raise ValueError(f"noninferiority: min_pairs must be >= 1, got {self.min_pairs}")
        if self.max_pairs < self.min_pairs:
            raise ValueError(f"noninferiority: max_pairs ({self.max_pairs}) must be >= min_pairs ({self.min_pairs})")

    @property
    def bounds(self) -> tuple[float, float]:
        """(promote at or below, reject at or above) on the log likelihood ratio."""
        return math.log(self.beta / (1 - self.alpha)), math.log((1 - self.beta) / self.alpha)

    def llr(self, wins, losses, n):
        """The log likelihood ratio of H1 (D = -delta) to H0 (D = 0); numpy arrays welcome."""
        n = np.asarray(n, dtype=float)
        d_hat = (np.asarray(wins) - np.asarray(losses)) / np.maximum(n, 1)
        s2 = (np.asarray(wins) + np.asarray(losses) + 1) / (n + 2)
        return -(n * self.delta / s2) * (d_hat + self.delta / 2)

    def decide(self, wins: int, losses: int, n: int, final: bool = False) -> Decision:
        """The decision after n pairs; `final`: no more pairs can be had, so an open question is
        settled as at the cap (by the point estimate)."""
        if n < 0 or wins < 0 or losses < 0 or wins + losses > n:
            raise ValueError(f"noninferiority: need 0 <= wins + losses <= n, got wins={wins}, losses={losses}, n={n}")
        llr = float(self.llr(wins, losses, n))
        promote_at, reject_at = self.bounds
        if n >= self.min_pairs and not (promote_at < llr < reject_at):
            return Decision("reject" if llr >= reject_at else "promote", n, wins, losses, llr, capped=False)
        if n >= self.max_pairs or final:
            outcome: Outcome = "reject" if n and (wins - losses) / n < -self.cap_split * self.delta else "promote"
            return Decision(outcome, n, wins, losses, llr, capped=True)
        return Decision(None, n, wins, losses, llr, capped=False)

    def describe(self, d: Decision) -> str:
        """One line: the test, the pairs and the decision's evidence (the gate's reason)."""
        promote_at, reject_at = self.bounds
        how = (f"undecided at the cap: change {d.diff:+.3f} vs -{self.cap_split * self.delta:.3f}"
               if d.capped else f"SPRT llr {d.llr:+.2f} vs [{promote_at:+.2f}, {reject_at:+.2f}]")
        return (f"non-inferiority test on the mastered settings (H0 no change vs H1 -{self.delta:.2f}, "
                f"alpha {self.alpha}, beta {self.beta}): {d.wins} won, {d.losses} lost of {d.n} pairs, {how}")


def operating_characteristic(rule: NonInferiorityRule, diff: float, discordance: float, step: int,
                             reps: int = 20_000, seed: int = 0) -> dict:
    """Simulated P(promote) and mean pairs used for pairs with true change `diff` and discordance
    `discordance`, looks every `step` pairs from `rule.min_pairs` (the pipeline's batch: one more
    episode per mastered setting and look, so `step` = mastered settings x batch)."""
    p_win, p_loss = (discordance + diff) / 2, (discordance - diff) / 2
    if min(p_win, p_loss) < 0 or discordance > 1:
        raise ValueError(f"operating_characteristic: diff={diff} impossible at discordance={discordance}")
    rng = np.random.default_rng(seed)
    looks = list(range(rule.min_pairs, rule.max_pairs, step)) + [rule.max_pairs]
    sizes = np.diff([0, *looks])
    draws = np.stack([rng.multinomial(k, [p_win, p_loss, 1 - p_win - p_loss], size=reps) for k in sizes], axis=1)
    wins, losses = draws[..., 0].cumsum(axis=1), draws[..., 1].cumsum(axis=1)
    n = np.asarray(looks, dtype=float)
    llr = rule.llr(wins, losses, n)
    promote_at, reject_at = rule.bounds
    decided = (llr <= promote_at) | (llr >= reject_at)
    decided[:, -1] = True
    first = decided.argmax(axis=1)
    idx = np.arange(reps)
    crossed = (llr[idx, first] <= promote_at) | (llr[idx, first] >= reject_at)
    at_cap = ~crossed  # decide(): the point estimate settles what the last look leaves open
    capped_reject = (wins[idx, first] - losses[idx, first]) / n[first] < -rule.cap_split * rule.delta
    reject = np.where(at_cap, capped_reject, llr[idx, first] >= reject_at)
    return {"diff": diff, "discordance": discordance, "step": step, "reps": reps,
            "p_promote": float(1 - reject.mean()), "mean_pairs": float(n[first].mean()),
            "p_capped": float(at_cap.mean())}
