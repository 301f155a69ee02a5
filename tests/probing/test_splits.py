"""Phrase-disjoint and leaking instance splits of the 340 x 4 probing samples (Sec. 3.2)."""

from __future__ import annotations

import pandas as pd
import pytest

from affprobe.taxonomy import AFFORDANCES, CATEGORIES, PAIRS
from prompts import load_instructions
from prompts.splits import SPLIT_KINDS, held_out_images, held_out_phrasings, split_samples

IMAGES_PER_CATEGORY = 4


@pytest.fixture(scope="module")
def index() -> pd.DataFrame:
    """The probing sample index: every instruction with each of its category's 4 images."""
    rows = [
        {
            "sample_id": f"{ins.id}@{k}",
            "instruction_id": ins.id,
            "object": ins.object,
            "affordance": ins.affordance,
            "phrasing": ins.phrasing,
            "image_path": f"tools/{ins.object}_{k:02d}/{ins.object}_{k:02d}_00000001_rgb.jpg",
            "instruction": ins.text,
        }
        for ins in load_instructions()
        for k in range(1, IMAGES_PER_CATEGORY + 1)
    ]
    return pd.DataFrame(rows)


def test_phrase_split_sizes_match_the_paper(index):
    train, test = split_samples(index, seed=0)
    assert len(index) == 1360
    assert (int(train.sum()), int(test.sum())) == (952, 408)
    assert not (train & test).any() and (train | test).all()
    assert index.loc[test, "instruction_id"].nunique() == 102
    assert index.loc[train, "instruction_id"].nunique() == 238


def test_phrase_split_holds_out_phrasings_not_images(index):
    for seed in (0, 1, 2):
        train, test = split_samples(index, seed=seed)
        keys = list(zip(index.object, index.affordance, index.phrasing, strict=True))
        train_pairs = {k for k, t in zip(keys, train, strict=True) if t}
        test_pairs = {k for k, t in zip(keys, test, strict=True) if t}
        assert train_pairs.isdisjoint(test_pairs)
        assert set(index.instruction[train]).isdisjoint(set(index.instruction[test]))
        # every pair keeps 7 phrasings for training and tests on 3, with all 4 images each
        per_pair = index[test].groupby(["object", "affordance"])
        assert per_pair["phrasing"].nunique().eq(3).all() and per_pair.size().eq(12).all()
        assert len(per_pair) == len(PAIRS)


def test_instance_split_leaks_every_test_string_into_training(index):
    train, test = split_samples(index, seed=0, kind="instance")
    assert (int(train.sum()), int(test.sum())) == (1020, 340)
    assert set(index.instruction[test]) <= set(index.instruction[train])
    assert set(index.instruction_id[test]) == set(index.instruction_id)
    images = index[test].groupby("object")["image_path"].nunique()
    assert images.eq(1).all() and set(images.index) == set(CATEGORIES)
    assert set(index.image_path[train]).isdisjoint(set(index.image_path[test]))


@pytest.mark.parametrize("kind", SPLIT_KINDS)
def test_splits_are_deterministic_per_seed_and_differ_across_seeds(index, kind):
    first = split_samples(index, seed=7, kind=kind)
    again = split_samples(index, seed=7, kind=kind)
    other = split_samples(index, seed=8, kind=kind)
    assert (first[1] == again[1]).all()
    assert (first[1] != other[1]).any()


def test_held_out_phrasings_cover_each_index_over_seeds():
    draws = [held_out_phrasings(seed) for seed in range(200)]
    assert all(len(d) == 34 and all(len(v) == 3 and len(set(v)) == 3 for v in d.values())
               for d in draws)
    assert held_out_phrasings(3) == held_out_phrasings(3)
    assert len({tuple(d.values()) for d in draws}) == 200
    for pair in PAIRS:
        seen = {k for d in draws for k in d[pair]}
        assert seen == set(range(10)), pair


def test_held_out_images_pick_one_image_per_category(index):
    held = held_out_images(index, seed=0)
    assert set(held) == set(CATEGORIES)
    for category, paths in held.items():
        assert len(paths) == 1 and paths[0].startswith(f"tools/{category}_")


def test_unknown_kind_names_the_valid_kinds(index):
    with pytest.raises(ValueError, match="'objects'.*phrase, instance"):
        split_samples(index, seed=0, kind="objects")


def test_split_without_training_samples_for_a_class_names_the_class(index):
    held = held_out_phrasings(0)
    is_cut = index.affordance == "cut"
    only_test_cut = [
        not cut or k in held[(o, a)]
        for cut, o, a, k in zip(is_cut, index.object, index.affordance, index.phrasing, strict=True)
    ]
    with pytest.raises(ValueError, match="affordance 'cut' without training samples"):
        split_samples(index[only_test_cut], seed=0)


def test_instance_split_needs_two_images_per_category(index):
    one_bowl_image = ~((index.object == "bowl") & ~index.image_path.str.contains("bowl_01"))
    with pytest.raises(ValueError, match="category 'bowl' has 1 image"):
        split_samples(index[one_bowl_image], seed=0, kind="instance")


def test_missing_columns_and_foreign_pairs_are_named(index):
    with pytest.raises(ValueError, match="image_path"):
        split_samples(index.drop(columns=["image_path"]), seed=0)
    foreign = index.copy()
    foreign.loc[0, "affordance"] = "cut"  # bowl has no cut
    with pytest.raises(ValueError, match=r"\('bowl', 'cut'\)"):
        split_samples(foreign, seed=0)


def test_every_class_keeps_training_samples_under_both_splits(index):
    for kind in SPLIT_KINDS:
        train, _ = split_samples(index, seed=0, kind=kind)
        assert set(index.affordance[train]) == set(AFFORDANCES)
