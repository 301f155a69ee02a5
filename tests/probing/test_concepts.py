"""Concept sets (prompts.concepts): the file format, the checks, group-disjoint splits, and the
paper's set giving exactly the paper's store."""

from __future__ import annotations

import csv
import itertools

import numpy as np
import pandas as pd
import pytest

from probing.cli import main
from probing.samples import build_samples, index_frame, pick_image_set
from prompts import load_instructions, prompt_set_hash
from prompts.concepts import (
    SHIPPED,
    ConceptSetError,
    as_concept_set,
    check_concepts,
    concept_problems,
    concept_set_hash,
    default_concepts,
    load_concepts,
    load_lexicon,
    write_shipped,
)
from prompts.splits import held_out_groups, held_out_phrasings, split_samples


def _write_csv(path, rows):
    with open(path, "w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
        writer.writeheader()
        writer.writerows(rows)
    return path


def test_the_shipped_concept_sets_are_the_prompt_set_relabelled(tmp_path):
    written = write_shipped(tmp_path)
    for path in written:
        assert path.read_bytes() == SHIPPED[path.stem].read_bytes(), path.name
    instructions = load_instructions()
    named = load_concepts(SHIPPED["named_object"])
    assert [(i.id, i.text, i.object) for i in named.items] == \
        [(i.id, i.text, i.object) for i in instructions]
    assert all(item.label == item.object for item in named.items)
    assert len(named.classes) == 17 and named.class_ids["bowl"] == 1
    paper = default_concepts()
    assert [item.label for item in paper.items] == [i.affordance for i in instructions]
    assert paper.class_ids == {a: i.affordance_id for i in instructions for a in [i.affordance]}


def test_the_paper_set_gives_the_papers_index_and_hash():
    """The index of the default set, built the way the paper's store is laid out (written here
    column by column from the prompt set, not through the concept code), byte for byte."""
    instructions = load_instructions()
    images = {c: [f"/img/{c}_{k}.png" for k in range(4)] for c in {i.object for i in instructions}}
    samples = build_samples(list(default_concepts().items), images)
    paired = [(ins, f"/img/{ins.object}_{k}.png") for ins in instructions for k in range(4)]
    expected = pd.DataFrame([
        {"sample_id": n, "instruction_id": ins.id, "phrasing": ins.phrasing, "object": ins.object,
         "affordance": ins.affordance, "affordance_id": ins.affordance_id, "image_path": path,
         "instruction": ins.text, "mismatched_image_path": str(s.mismatched_image)}
        for n, ((ins, path), s) in enumerate(zip(paired, samples, strict=True))
    ])
    frame = index_frame(samples, "affordance")
    assert frame.to_csv(index=False) == expected.to_csv(index=False)
    assert concept_set_hash(default_concepts()) == prompt_set_hash(instructions)
    assert concept_set_hash(as_concept_set(instructions)) == prompt_set_hash(instructions)


def test_the_paper_sets_phrase_split_is_the_papers_draw():
    index = pd.DataFrame([dict(instruction_id=i.id, object=i.object, affordance=i.affordance,
                               phrasing=i.phrasing, image_path=f"{i.object}_{k}.png")
                          for i in load_instructions() for k in range(2)])
    for seed in (0, 41, 42, 43):
        held = held_out_phrasings(seed)
        assert held_out_groups(index, seed) == {p: set(v) for p, v in held.items()}


def _concept_index(rng: np.random.Generator, n_labels: int, n_objects: int) -> pd.DataFrame:
    """A random concept index: labels x objects cells, each with 4-8 groups of 1-3
    instructions shown on 1-3 images of 5 scenes."""
    rows = []
    for label, obj in itertools.product(range(n_labels), range(n_objects)):
        for g in range(int(rng.integers(4, 9))):
            for t in range(int(rng.integers(1, 4))):
                instruction = f"i{label}.{obj}.{g}.{t}"
                for scene in rng.choice(5, size=int(rng.integers(1, 4)), replace=False):
                    rows.append(dict(sample_id=len(rows), instruction_id=instruction,
                                     scene=f"s{scene}", object=f"o{obj}", motion=f"m{label}",
                                     motion_id=label + 1, image_path=f"s{scene}.png",
                                     instruction=instruction, group=f"g{label}.{obj}.{g}"))
    return pd.DataFrame(rows)


@pytest.mark.parametrize("held_out", [1, 3])
def test_phrase_splits_hold_out_whole_groups_k_per_cell(held_out):
    rng = np.random.default_rng(0)
    for trial in range(10):
        index = _concept_index(rng, n_labels=3, n_objects=2)
        train, test = split_samples(index, seed=trial, kind="phrase", held_out=held_out)
        assert not (train & test).any() and (train | test).all()
        sides = index.assign(test=test).groupby("group")["test"].nunique()
        assert (sides == 1).all(), "a group on both sides"
        instructions = index.assign(test=test).groupby("instruction_id")["test"].nunique()
        assert (instructions == 1).all(), "an instruction on both sides"
        per_cell = index[test].groupby(["object", "motion"])["group"].nunique()
        assert len(per_cell) == 6 and (per_cell == held_out).all()
    again = split_samples(index, seed=9, kind="phrase", held_out=held_out)
    assert np.array_equal(again[1], test)


def test_column_splits_hold_out_whole_values():
    index = _concept_index(np.random.default_rng(1), n_labels=2, n_objects=2)
    for seed in range(10):
        train, test = split_samples(index, seed, "column:scene")
        assert not set(index.loc[train, "scene"]) & set(index.loc[test, "scene"])
        assert index.loc[test, "scene"].nunique() == round(0.3 * index["scene"].nunique())
    with pytest.raises(ValueError, match="no column 'room'"):
        split_samples(index, 0, "column:room")


@pytest.fixture()
def images(tmp_path):
    from PIL import Image

    paths = []
    for k in range(3):
        paths.append(tmp_path / f"scene{k}.png")
        Image.new("RGB", (32, 24), (40 * k, 90, 200)).save(paths[-1])
    return paths


def test_every_problem_of_a_concept_file_is_one_line_naming_its_row(tmp_path, images):
    rows = [dict(instruction="Move it up.", label="up", group="a", image="scene0.png"),
            dict(instruction="Move it up.", label="up", group="a", image="scene0.png"),  # dup
            dict(instruction="Move it up.", label="down", group="a", image="scene1.png"),
            dict(instruction="Lift it.", label="up", group="b", image="scene1.png"),
            dict(instruction="Lift it.", label="up", group="c", image="scene2.png"),
            dict(instruction="Lower it.", label="down", group="d", image="missing.png")]
    concepts = load_concepts(_write_csv(tmp_path / "motion.csv", rows))
    problems = concept_problems(concepts, held_out=2)
    text = "\n".join(problems)
    assert f"{tmp_path}/motion.csv:3: duplicate of line 2" in text
    assert "motion.csv:4: the instruction 'Move it up.' has label 'down' here and 'up'" in text
    assert "motion.csv:6: the instruction 'Lift it.' is in group 'c' here and 'b' on line 5" \
        in text
    assert f"motion.csv:7: image {tmp_path / 'missing.png'} not found" in text
    assert "motion.csv:4: label 'down' has 2 group(s) (lines 4, 7); the phrase split holds " \
        "out 2 of each (object, label) and needs at least 3" in text
    assert len(problems) == 5
    with pytest.raises(ConceptSetError, match="^5 problems:"):
        check_concepts(concepts, held_out=2)


def test_a_concept_file_with_bad_columns_is_refused_naming_them(tmp_path):
    path = _write_csv(tmp_path / "scenes.csv", [dict(instruction="x", label="a", object="bowl",
                                                     sample_id=1, room="k", room_id=2)])
    with pytest.raises(ConceptSetError) as err:
        load_concepts(path)
    assert err.value.errors == [
        f"{path}:1: column 'sample_id' would overwrite an index column of the store; rename it",
        f"{path}:1: columns 'room' and 'room_id' would read as a second label (the label is "
        "'scenes', scenes_id); rename one"]
    with pytest.raises(ConceptSetError, match="neither an 'image' nor an 'object' column"):
        load_concepts(_write_csv(tmp_path / "b.csv", [dict(instruction="x", label="a")]))
    with pytest.raises(ConceptSetError, match="concept name 'object'"):
        load_concepts(_write_csv(tmp_path / "object.csv",
                                 [dict(instruction="x", label="a", object="bowl")]))


def test_a_label_word_inside_an_instruction_is_refused_with_a_lexicon(tmp_path, images):
    rows = [dict(instruction=f"{verb} the box {where}.", label=label, image=f"scene{k}.png")
            for k, (verb, where, label) in enumerate([("Slide", "a bit", "left"),
                                                      ("Nudge", "leftwards", "left"),
                                                      ("Push", "away", "right")])]
    concepts = load_concepts(_write_csv(tmp_path / "direction.csv", rows))
    lexicon = load_lexicon(_write_text(tmp_path / "lexicon.txt", "left: leftward\n# comment\n"),
                           concepts.classes)
    problems = concept_problems(concepts, held_out=0, lexicon=lexicon)
    assert problems == [f"{tmp_path}/direction.csv:3: the instruction 'Nudge the box leftwards.' "
                        "says 'leftwards', a word of label(s) left in the lexicon: the label "
                        "would be read off the text"]
    assert concept_problems(concepts, held_out=0) == []
    with pytest.raises(ConceptSetError, match="lexicon.txt:1: expected 'label: word"):
        load_lexicon(_write_text(tmp_path / "lexicon.txt", "north: up\n"), concepts.classes)


def _write_text(path, text):
    path.write_text(text)
    return path


def test_probe_extract_refuses_a_leaking_file_before_the_model_is_looked_at(tmp_path, images,
                                                                             capsys):
    rows = [dict(instruction=f"Go {label} now, {k}.", label=label, image=f"scene{k % 3}.png")
            for label in ("up", "down") for k in range(5)]
    path = _write_csv(tmp_path / "motion.csv", rows)
    lexicon = _write_text(tmp_path / "words.txt", "up: upward\n")
    out = tmp_path / "store"
    code = main(["extract", "--model", str(tmp_path / "no-such-model"), "--concepts", str(path),
                 "--lexicon", str(lexicon), "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and not out.exists()
    assert "10 problems:" in err and "no-such-model" not in err
    assert "motion.csv:2: the instruction 'Go up now, 0.' says 'up', a word of label(s) up" in err


def test_the_mismatched_condition_is_refused_for_rows_with_their_own_image(tmp_path, images,
                                                                             capsys):
    rows = [dict(instruction=f"Go {label} {k}.", label=label, image="scene0.png")
            for label in ("up", "down") for k in range(4)]
    path = _write_csv(tmp_path / "motion.csv", rows)
    code = main(["extract", "--model", "tiny", "--concepts", str(path), "--held-out-groups", "1",
                 "--conditions", "full,mismatched", "--out", str(tmp_path / "s"),
                 "--no-progress"])
    assert code == 2 and not (tmp_path / "s").exists()
    assert "motion.csv:2: the mismatched condition shows another category's image" in \
        capsys.readouterr().err


def test_rows_naming_an_object_take_its_picked_images(tmp_path):
    rows = [dict(instruction=f"Task {k} for the {obj}.", label=f"c{k % 2}", object=obj)
            for obj in ("bowl", "widget") for k in range(4)]  # a category outside UMD too
    concepts = load_concepts(_write_csv(tmp_path / "task.csv", rows))
    images = pick_image_set({"bowl": ["/b0.png", "/b1.png"], "widget": ["/k0.png", "/k1.png"]})
    samples = build_samples(list(concepts.items), images)
    frame = index_frame(samples, concepts.name)
    assert len(frame) == 16
    assert list(frame.columns) == ["sample_id", "instruction_id", "object", "task", "task_id",
                                   "image_path", "instruction", "mismatched_image_path"]
    assert set(frame.loc[frame["object"] == "widget", "image_path"]) == {"/k0.png", "/k1.png"}
    assert set(frame.loc[frame["object"] == "widget", "mismatched_image_path"]) == \
        {"/b0.png", "/b1.png"}
    assert frame.groupby("task")["task_id"].unique().to_dict() == {"c0": [1], "c1": [2]}
