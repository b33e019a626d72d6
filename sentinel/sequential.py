"""Stop measuring a setting as soon as its boundary class is decided: two truncated Wald SPRTs.

Boundary selection only needs the class of a setting's success probability p: "below" tau_low,
"inside" [tau_low, tau_high] (edges inclusive, as `select_boundary`) or "above" tau_high.
Episodes run `batch` at a time; after each batch the rule looks at (successes, n) and either
decides or asks for another batch, up to `max_episodes` (the fixed budget).

Test. At each threshold t a Wald SPRT of p <= t - delta against p >= t + delta (both clipped
into (0, 1)), with alpha = beta, on the log-likelihood ratio
llr = s log(p1/p0) + (n - s) log((1-p1)/(1-p0)): llr >= log((1-alpha)/alpha) says "p >= t",
llr <= -log((1-alpha)/alpha) says "p < t". The setting is "below" once the tau_low test says
p < tau_low, "above" once the tau_high test says p > tau_high, "inside" once both say so. The
stopping region depends on (successes, n) only, so `decide` is a pure function of the counts.
At the cap the class is the point estimate's, exactly `select_boundary`'s rule.

What is controlled, and where. For p at least delta away from both thresholds (outside the
indifference zones [t - delta, t + delta]) the probability of the wrong class is at most 5%
for the defaults (delta 0.15, alpha 0.05, batch 6, budget 30): computed exactly, not by Wald's
approximation, by `SequentialRule.worst_error` (an enumeration over the binomial looks,
truncation included), which gives 2.6%. Other budgets and batches must be checked the same way:
the truncation at the cap is not covered by Wald's bounds. Inside a zone nothing is promised:
the answer drifts from the lower to the upper class as p crosses t, with a 50/50 coin at p = t,
and the fixed 30-episode rule is no better there (at p = 0.8 it errs 43% of the time).

Why these choices. The error can only be controlled outside a zone the budget can resolve: the
fixed 30-episode rule itself misclassifies p = 0.3 or 0.7 7.7% of the time, and with delta = 0.1
this test's exact worst case never drops below that, whatever alpha (7.7% at alpha 0.001, 8.5%
at 0.05); delta = 0.15 is the smallest round zone the budget resolves (the fixed rule errs 2.3%
at p = 0.35). Clopper-Pearson bounds with a Bonferroni
split over the 5 looks were the alternative (needing scipy's beta quantiles): at 0.5% per look
and side they reach the same error with more episodes (64% of the budget on the measured SRs
against 56%; p = 1 needs 18 episodes, the SPRT 12); at 1% per look they use 55% but misclassify
8.1% of the measured SRs against the SPRT's 7.6%. On the measured base-policy SRs
(`python -m bench.sequential`) the defaults use 56% of the fixed budget and misclassify 7.6% of
settings against the fixed rule's 7.0%: 10 of those 19 SRs lie inside a zone, one at 0.80
exactly. No first batch of 6 can say "below" or "above" at this error (0/6 happens 7.5% of the
time at p = 0.35), so even p = 0 or 1 costs 12 episodes. The 50% episode target is reachable
(delta 0.14, alpha 0.105: 47%) only by also stopping on 1/12, 2/18, 3/24 (and mirrored), which
errs 7.2% at the zone edges and 8.3% on the measured SRs.

In the pipeline the batch is the worker's K (`rollout.envs_per_worker`, default 4): looks every
4 episodes. Measured with `python -m bench.sequential --batch 4` (docs/benchmarks.md): 40% of
the fixed budget, exact worst error outside the zones 4.7%, misclassification 9.9% of the measured SRs (the fixed rule
7.1%); with K = 8: 44%, 4.85%, 9.0%. On a GPU all episodes of a setting are one batch, so the rule is the fixed one.
"""
from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from itertools import islice
from typing import Literal

Decision = Literal["below", "inside", "above"]
DELTA = 0.15
ALPHA = 0.05
BATCH = 6
MAX_EPISODES = 30
_EPS = 1e-3  # clip of the SPRT hypotheses into (0, 1), where t -+ delta leaves it: keeps the logs finite


def _check(tau_low: float, tau_high: float, delta: float, alpha: float, max_episodes: int) -> None:
    for name, value in (("tau_low", tau_low), ("tau_high", tau_high)):
        if not 0 <= value <= 1:
            raise ValueError(f"sequential: {name} must be in [0, 1], got {value}")
    if tau_low > tau_high:
        raise ValueError(f"sequential: tau_low must be <= tau_high, got {tau_low} > {tau_high}")
    if not 0 < delta <= 0.5:
        raise ValueError(f"sequential: delta must be in (0, 0.5], got {delta}")
    if not 0 < alpha < 0.5:
        raise ValueError(f"sequential: alpha must be in (0, 0.5), got {alpha}")
    if max_episodes < 1:
        raise ValueError(f"sequential: max_episodes must be >= 1, got {max_episodes}")


def classify(successes: int, n: int, tau_low: float, tau_high: float) -> Decision:
    """Class of the point estimate successes / n, with `select_boundary`'s inclusive edges."""
    sr = successes / n
    return "below" if sr < tau_low else "above" if sr > tau_high else "inside"


def _sprt(successes: int, n: int, t: float, delta: float, alpha: float) -> int:
    """+1: p >= t decided, -1: p < t decided, 0: undecided (one Wald SPRT, alpha = beta)."""
    p0 = min(max(t - delta, _EPS), 1 - _EPS)
    p1 = min(max(t + delta, _EPS), 1 - _EPS)
    llr = successes * math.log(p1 / p0) + (n - successes) * math.log((1 - p1) / (1 - p0))
    bound = math.log((1 - alpha) / alpha)
    return 1 if llr >= bound else -1 if llr <= -bound else 0


def decide(successes: int, n: int, tau_low: float = 0.2, tau_high: float = 0.8, *, delta: float = DELTA,
           alpha: float = ALPHA, max_episodes: int = MAX_EPISODES) -> Decision | None:
    """The class of p after `successes` of `n` episodes, or None while undecided (see module docstring)."""
    _check(tau_low, tau_high, delta, alpha, max_episodes)
    if n < 0:
        raise ValueError(f"sequential: n must be >= 0, got {n}")
    if not 0 <= successes <= n:
        raise ValueError(f"sequential: successes must be in [0, {n}], got {successes}")
    if n >= max_episodes:
        return classify(successes, n, tau_low, tau_high)
    low = 1 if tau_low == 0 else _sprt(successes, n, tau_low, delta, alpha)  # nothing lies below 0
    high = -1 if tau_high == 1 else _sprt(successes, n, tau_high, delta, alpha)  # nor above 1
    if low < 0:
        return "below"
    if high > 0:
        return "above"
    if low > 0 and high < 0:
        return "inside"
    return None


@dataclass(frozen=True)
class SequentialRule:
    """The sequential boundary test with its settings, for a rollout loop (see `run` for the loop)."""

    tau_low: float = 0.2
    """Lower edge of the boundary band (inclusive)."""
    tau_high: float = 0.8
    """Upper edge of the boundary band (inclusive)."""
    delta: float = DELTA
    """Half-width of the indifference zone around each threshold."""
    alpha: float = ALPHA
    """Error rate of each SPRT (alpha = beta)."""
    batch: int = BATCH
    """Episodes per look (parallel envs)."""
    max_episodes: int = MAX_EPISODES
    """Budget per setting; at it the point estimate decides."""

    def __post_init__(self) -> None:
        _check(self.tau_low, self.tau_high, self.delta, self.alpha, self.max_episodes)
        if self.batch < 1:
            raise ValueError(f"sequential: batch must be >= 1, got {self.batch}")

    def decide(self, successes: int, n: int) -> Decision | None:
        return decide(successes, n, self.tau_low, self.tau_high, delta=self.delta, alpha=self.alpha,
                      max_episodes=self.max_episodes)

    def next_batch(self, n: int) -> int:
        """Episodes to run after n: min(batch, max_episodes - n), 0 at the cap."""
        if n < 0:
            raise ValueError(f"sequential: n must be >= 0, got {n}")
        return max(0, min(self.batch, self.max_episodes - n))

    def run(self, outcomes: Iterable[bool]) -> tuple[Decision, int]:
        """Consume episode outcomes batch by batch until decided: (class, episodes used).

        Raises ValueError if the stream ends before a decision."""
        it = iter(outcomes)
        successes = n = 0
        while (decision := self.decide(successes, n)) is None:  # at the cap decide always answers
            batch = list(islice(it, self.next_batch(n)))
            if len(batch) < self.next_batch(n):
                raise ValueError(f"sequential: outcome stream ended undecided after {n + len(batch)} episodes")
            successes, n = successes + sum(map(bool, batch)), n + len(batch)
        return decision, n

    def operating_characteristic(self, p: float) -> tuple[dict[str, float], float]:
        """Exactly, for true success probability p: P(each class) and the expected episodes used."""
        alive, n, probs, episodes = {0: 1.0}, 0, {"below": 0.0, "inside": 0.0, "above": 0.0}, 0.0
        while alive:
            m = self.next_batch(n)
            step = [math.comb(m, k) * p**k * (1 - p) ** (m - k) for k in range(m + 1)]
            counts: dict[int, float] = {}
            for s, w in alive.items():
                for k, q in enumerate(step):
                    counts[s + k] = counts.get(s + k, 0.0) + w * q
            n, alive = n + m, {}
            for s, w in counts.items():
                decision = self.decide(s, n)
                if decision is None:
                    alive[s] = w
                else:
                    probs[decision] += w
                    episodes += w * n
        return probs, episodes

    def worst_error(self, grid: int = 200) -> float:
        """Largest exact misclassification over p = i / grid outside the indifference zones."""
        worst = 0.0
        for i in range(grid + 1):
            p = i / grid
            if min(abs(p - self.tau_low), abs(p - self.tau_high)) < self.delta - 1e-12:
                continue
            probs, _ = self.operating_characteristic(p)
            worst = max(worst, 1 - probs[classify(i, grid, self.tau_low, self.tau_high)])
        return worst


def sequential_boundary(results, tau_low: float, tau_high: float, delta: float, alpha: float,
                        budgets: dict[str, int]) -> list[str]:
    """Names of the settings whose sequential measurement (`SettingResult`s stopped by the rule, each
    with its fixed budget in `budgets`) the SPRT classed "inside"; at the cap that is the point
    estimate's class, as `select_boundary`."""
    return [r.setting for r in results
            if decide(r.successes, r.episodes, tau_low, tau_high, delta=delta, alpha=alpha,
                      max_episodes=budgets.get(r.setting, r.episodes)) == "inside"]
