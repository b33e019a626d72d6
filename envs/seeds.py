"""Seed namespaces: every env seed the pipeline resets a scene with, derived here and nowhere else.

An episode of setting `s` resets with env seed `s.seed + offset`; the offset lies in the namespace
of the stage that runs it. Namespaces are half-open ranges of offsets that do not overlap
(`LAYOUT`, checked at import), every index into one is checked against its size
(`Namespace.offset` raises `SeedRangeError`), and the config validators bound what a run can ask
for (episodes, rounds, attempts, replicates; `sentinel.config`), so no round or attempt count can
make two stages meet. Setting seeds are below `SETTING_SEED_LIMIT`, so an env seed stays below
2**31 (ManiSkill and numpy take seeds below 2**32).

    namespace   offsets                          read by
    dev         [0, 50,000)                      the round's measure, the verdict, the gate's extensions,
                                                 videos, the final evaluation's dev column: all that decides
    selection-fixed [50,000, 100,000)            the sequential boundary selection with `selection.fresh_starts`
                                                 off: every round on the same starts (the layout before fresh ones)
    confirm     [100,000, 200,000)               re-measures that confirm a finding selected on dev seeds
                                                 (bench.forgetting: each setting's best round against the last;
                                                 a final evaluation `--final confirm`); decides nothing
    demos       [1,000,000, 2,000,000)           scripted expert demos (envs/demos.py)
    ecgen       [2,000,000, 12,000,000)          EC-Gen pretraining: 100,000 per ECGenConfig.seed (< 100)
    frontier    [12,000,000, 20,000,000)         reserved: screening proposed settings
    collection  [20,000,000, 1,620,000,000)      the policy's collection and the expert control's: a block
                                                 of 10,000 per (replicate, round, attempt)
    selection   [1,700,000,000, 1,860,000,000)   the sequential boundary selection: a block of 10,000 per
                                                 (replicate, round), so each round's test has its own starts
                                                 and its misclassifications are independent across rounds
                                                 (a retry of a rejected round re-selects on its round's block)
    test        [2,000,000,000, 2,000,100,000)   the sealed test block: only a final evaluation `--final test`

The dev block's first offsets are the seeds every result before this module was reported on (and
every default was chosen on): a development set. The test block is new and read by nothing that
decides anything.
"""
from __future__ import annotations

from typing import NamedTuple

__all__ = ["ATTEMPTS", "BLOCKS", "COLLECTION", "COLLECT_BLOCK", "CONFIRM", "DEMOS", "DEV", "ECGEN", "FRONTIER",
           "LAYOUT", "MAX_EPISODES", "REPLICATES", "ROUNDS", "SELECTION", "SELECTION_FIXED", "SETTING_SEED_LIMIT",
           "TEST", "Namespace", "SeedRangeError", "block", "block_offset", "check_layout", "collection_block",
           "collection_offset", "ecgen_offset", "namespace_of", "selection_offset", "train_seed"]

SETTING_SEED_LIMIT = 2**20
"""A setting's own `seed` is below this (envs/settings.py validates it)."""
MAX_EPISODES = 10_000
"""Most episodes one setting may ask of a namespace in one evaluation: a setting's `episodes`,
`eval_episodes`, `verdict.boundary_episodes` and `gate.max_pairs` are capped by it, so the dev
namespace holds an evaluation plus the gate's extensions, and selection its SPRT's episodes."""
COLLECT_BLOCK = 10_000
"""Seeds of one collection block: collect.starts x collect.attempts must fit."""
ATTEMPTS = 10
"""Collection attempts of one round (the first and the retries after rejected candidates)."""
ROUNDS = 1000
"""Rounds of one lineage (a nightly loop for almost three years)."""
REPLICATES = 16
"""Replicates of one arm (their own collection blocks and training seeds)."""
ECGEN_STRIDE = 100_000
"""EC-Gen attempts per setting and `ECGenConfig.seed`."""
ECGEN_SEEDS = 100
"""`ECGenConfig.seed` values with a stride of their own."""


class SeedRangeError(ValueError):
    """An index that would leave its namespace."""


class Namespace(NamedTuple):
    name: str
    start: int
    size: int

    @property
    def stop(self) -> int:
        return self.start + self.size

    def offset(self, index: int, count: int = 1) -> int:
        """Offset of index `index` (and the `count` - 1 after it) in this namespace."""
        if index < 0 or count < 0 or index + count > self.size:
            raise SeedRangeError(f"seed namespace '{self.name}' holds {self.size} seeds; indices "
                                 f"[{index}, {index + count}) leave it")
        return self.start + index


DEV = Namespace("dev", 0, 50_000)
SELECTION_FIXED = Namespace("selection-fixed", 50_000, 50_000)
CONFIRM = Namespace("confirm", 100_000, 100_000)
DEMOS = Namespace("demos", 1_000_000, 1_000_000)
ECGEN = Namespace("ecgen", 2_000_000, ECGEN_SEEDS * ECGEN_STRIDE)
FRONTIER = Namespace("frontier", 12_000_000, 8_000_000)
COLLECTION = Namespace("collection", 20_000_000, REPLICATES * ROUNDS * ATTEMPTS * COLLECT_BLOCK)
SELECTION = Namespace("selection", 1_700_000_000, REPLICATES * ROUNDS * MAX_EPISODES)
TEST = Namespace("test", 2_000_000_000, 100_000)
LAYOUT: tuple[Namespace, ...] = (DEV, SELECTION_FIXED, CONFIRM, DEMOS, ECGEN, FRONTIER, COLLECTION, SELECTION, TEST)
BY_NAME = {ns.name: ns for ns in LAYOUT}
BLOCKS = ("dev", "confirm", "test")
"""The blocks a final evaluation can read: dev (what decided), confirm (fresh starts that no decision
reads, for checking a dev finding during development) and the sealed test block (read once)."""


def check_layout(layout: tuple[Namespace, ...] = LAYOUT) -> None:
    """The namespaces are sorted, disjoint, and every env seed they give is below 2**31."""
    for a, b in zip(layout, layout[1:]):
        if a.stop > b.start:
            raise AssertionError(f"seed namespaces '{a.name}' [{a.start}, {a.stop}) and '{b.name}' "
                                 f"[{b.start}, {b.stop}) overlap")
    if layout[-1].stop + SETTING_SEED_LIMIT > 2**31:
        raise AssertionError(f"seed namespace '{layout[-1].name}' ends at {layout[-1].stop}: with a setting seed "
                             f"up to {SETTING_SEED_LIMIT} an env seed would pass 2**31")


check_layout()


def namespace_of(offset: int) -> str:
    """The namespace an offset (env seed minus the setting's seed) lies in; "none" outside all."""
    for ns in LAYOUT:
        if ns.start <= offset < ns.stop:
            return ns.name
    return "none"


def block(name: str) -> Namespace:
    """The final evaluation's block by name ('dev', 'confirm' or 'test')."""
    if name not in BLOCKS:
        raise ValueError(f"final evaluation block must be one of {', '.join(BLOCKS)}, got {name!r}")
    return BY_NAME[name]


def _round_slot(stage: str, replicate: int, round_: int) -> int:
    """Index of (replicate, round) among a stage's per-round blocks; round 0 (before any round) reads
    round 1's. Out-of-range values are refused with the stage named."""
    if not 0 <= replicate < REPLICATES:
        raise SeedRangeError(f"{stage} replicate must be in [0, {REPLICATES}), got {replicate}")
    if not 1 <= max(round_, 1) <= ROUNDS:
        raise SeedRangeError(f"{stage} round must be in [1, {ROUNDS}], got {round_}")
    return replicate * ROUNDS + max(round_, 1) - 1


def collection_block(replicate: int, round_: int, attempt: int, fresh_starts: bool = True) -> int:
    """Index of the collection block of attempt `attempt` (0: the first) of round `round_` of
    replicate `replicate`. Fresh starts give every round its own blocks; otherwise only retries
    move on (every round of the replicate starts on the same block)."""
    if not 0 <= attempt < ATTEMPTS:
        raise SeedRangeError(f"collection attempt must be in [0, {ATTEMPTS}), got {attempt}")
    slot = _round_slot("collection", replicate, round_)
    return (slot if fresh_starts else replicate * ROUNDS) * ATTEMPTS + attempt


def selection_offset(replicate: int, round_: int, fresh_starts: bool = True) -> int:
    """First offset of the boundary selection's starts in round `round_` of replicate `replicate`
    (`MAX_EPISODES` of them, the most a setting's SPRT may ask). Fresh starts: a block of its own per
    (replicate, round); otherwise the same starts for every round and replicate (`SELECTION_FIXED`)."""
    if not fresh_starts:
        return SELECTION_FIXED.offset(0, MAX_EPISODES)
    return SELECTION.offset(_round_slot("selection", replicate, round_) * MAX_EPISODES, MAX_EPISODES)


def block_offset(block: int) -> int:
    """First offset of collection block `block` (`COLLECT_BLOCK` seeds)."""
    return COLLECTION.offset(block * COLLECT_BLOCK, COLLECT_BLOCK)


def collection_offset(replicate: int, round_: int, attempt: int, fresh_starts: bool = True) -> int:
    """First offset of the collection block of (replicate, round, attempt)."""
    return block_offset(collection_block(replicate, round_, attempt, fresh_starts))


def ecgen_offset(ecgen_seed: int, index: int) -> int:
    """Offset of EC-Gen attempt `index` under `ECGenConfig.seed` = `ecgen_seed`."""
    if not 0 <= ecgen_seed < ECGEN_SEEDS:
        raise SeedRangeError(f"ECGenConfig.seed must be in [0, {ECGEN_SEEDS}), got {ecgen_seed}")
    if not 0 <= index < ECGEN_STRIDE:
        raise SeedRangeError(f"EC-Gen attempt index must be in [0, {ECGEN_STRIDE}), got {index}")
    return ECGEN.offset(ecgen_seed * ECGEN_STRIDE + index)


def train_seed(seed: int, replicate: int) -> int:
    """The adapter's training seed of replicate `replicate` (replicate 0 keeps `train.seed`)."""
    return seed + 1_000_003 * replicate
