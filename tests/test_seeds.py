"""Seed namespaces (envs/seeds.py): disjoint by construction, bounded by the config, and what each
stage actually resets with."""
from __future__ import annotations

import itertools

import pytest
from pydantic import ValidationError

from envs import seeds
from sentinel.config import LoopConfig, loop_config


def test_the_namespaces_are_disjoint_and_every_env_seed_fits_the_simulator():
    seeds.check_layout()
    spans = sorted((ns.start, ns.stop) for ns in seeds.LAYOUT)
    assert all(a_stop <= b_start for (_, a_stop), (b_start, _) in itertools.pairwise(spans))
    assert seeds.LAYOUT[-1].stop + seeds.SETTING_SEED_LIMIT <= 2**31
    assert {ns.name for ns in seeds.LAYOUT} >= {"dev", "selection", "ecgen", "collection", "test"}
    with pytest.raises(AssertionError, match="overlap"):
        seeds.check_layout((seeds.Namespace("a", 0, 10), seeds.Namespace("b", 5, 10)))


def test_every_offset_maps_back_to_its_namespace():
    for ns in seeds.LAYOUT:
        assert seeds.namespace_of(ns.start) == seeds.namespace_of(ns.stop - 1) == ns.name
    assert seeds.namespace_of(seeds.COLLECTION.stop) == "none"


def test_an_index_past_its_namespace_is_refused_with_the_namespace_named():
    with pytest.raises(seeds.SeedRangeError, match="'selection-fixed' holds 50000"):
        seeds.SELECTION_FIXED.offset(49_999, 2)
    with pytest.raises(seeds.SeedRangeError, match="selection round must be in"):
        seeds.selection_offset(0, seeds.ROUNDS + 1)
    with pytest.raises(seeds.SeedRangeError, match="selection replicate must be in"):
        seeds.selection_offset(seeds.REPLICATES, 1)
    with pytest.raises(seeds.SeedRangeError, match="attempt must be in"):
        seeds.collection_block(0, 2, seeds.ATTEMPTS)
    with pytest.raises(seeds.SeedRangeError, match="replicate must be in"):
        seeds.collection_block(seeds.REPLICATES, 1, 0)
    with pytest.raises(seeds.SeedRangeError, match="round must be in"):
        seeds.collection_block(0, seeds.ROUNDS + 1, 0)
    with pytest.raises(seeds.SeedRangeError, match="ECGenConfig.seed"):
        seeds.ecgen_offset(seeds.ECGEN_SEEDS, 0)


def test_no_replicate_round_or_attempt_shares_a_collection_block_and_all_stay_in_the_namespace():
    corners = [(r, k, a) for r in (0, 1, seeds.REPLICATES - 1) for k in (1, 2, 3, seeds.ROUNDS)
               for a in (0, 1, seeds.ATTEMPTS - 1)]
    blocks = {c: seeds.collection_block(*c) for c in corners}
    assert len(set(blocks.values())) == len(blocks)
    for c in corners:
        first = seeds.collection_offset(*c)
        last = first + seeds.COLLECT_BLOCK - 1
        assert seeds.namespace_of(first) == seeds.namespace_of(last) == "collection"
    # without fresh starts every round of a replicate reuses its first blocks; retries and replicates still move
    assert {seeds.collection_block(0, k, 0, fresh_starts=False) for k in (1, 5, 900)} == {0}
    assert seeds.collection_block(0, 3, 2, fresh_starts=False) == 2
    assert seeds.collection_block(1, 3, 0, fresh_starts=False) != seeds.collection_block(0, 3, 0, fresh_starts=False)


def test_each_round_and_replicate_selects_on_its_own_starts_unless_fresh_starts_is_off():
    """A setting's whole SPRT budget (up to MAX_EPISODES) fits in its block; no two (replicate,
    round) blocks meet; without fresh starts every round reads the same fixed starts."""
    from envs.settings import MAX_EPISODES

    corners = [(r, k) for r in (0, 1, seeds.REPLICATES - 1) for k in (1, 2, 3, seeds.ROUNDS)]
    firsts = {c: seeds.selection_offset(*c) for c in corners}
    spans = sorted((f, f + MAX_EPISODES) for f in firsts.values())
    assert len(spans) == len(corners)
    assert all(a_stop <= b_start for (_, a_stop), (b_start, _) in itertools.pairwise(spans))
    for first, stop in spans:
        assert seeds.namespace_of(first) == seeds.namespace_of(stop - 1) == "selection"
    assert seeds.selection_offset(0, 0) == seeds.selection_offset(0, 1)  # round 0 (no round yet) reads round 1's
    fixed = {seeds.selection_offset(r, k, fresh_starts=False) for r, k in corners}
    assert fixed == {seeds.SELECTION_FIXED.start}
    assert seeds.namespace_of(seeds.SELECTION_FIXED.start + MAX_EPISODES - 1) == "selection-fixed"


def test_the_config_bounds_what_the_dev_and_selection_namespaces_must_hold():
    """Every evaluation reads dev offsets [0, episodes + the gate's extensions), selection [0, episodes):
    with the validators' caps both stay inside their namespaces."""
    from envs.settings import MAX_EPISODES

    fields = LoopConfig.model_fields
    cap = lambda f: next(m.le for m in f.metadata if hasattr(m, "le"))  # noqa: E731
    dev_need = max(MAX_EPISODES, cap(fields["eval_episodes"]),
                   cap(type(loop_config("default").verdict).model_fields["boundary_episodes"])) \
        + cap(type(loop_config("default").gate).model_fields["max_pairs"])
    assert dev_need <= seeds.DEV.size
    assert MAX_EPISODES <= seeds.SELECTION_FIXED.size
    assert fields["replicate"].metadata and loop_config("default", {"replicate": seeds.REPLICATES - 1}).replicate
    with pytest.raises(ValueError, match="replicate"):
        loop_config("default", {"replicate": seeds.REPLICATES})
    with pytest.raises((ValueError, ValidationError), match="seed"):
        from envs.settings import Setting
        Setting(name="x", family="pick_cube", seed=seeds.SETTING_SEED_LIMIT)


def test_a_final_evaluation_reads_the_dev_confirm_or_sealed_test_block_only():
    assert seeds.block("dev") is seeds.DEV and seeds.block("test") is seeds.TEST
    assert seeds.block("confirm") is seeds.CONFIRM
    with pytest.raises(ValueError, match="'collection'"):
        seeds.block("collection")


def test_replicate_zero_keeps_the_training_seed_and_replicates_differ():
    assert seeds.train_seed(0, 0) == 0
    assert len({seeds.train_seed(0, r) for r in range(seeds.REPLICATES)}) == seeds.REPLICATES
