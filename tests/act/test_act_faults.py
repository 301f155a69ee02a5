"""``affprobe act`` killed, rerun, tampered with or given bad values: nothing lost, nothing
silently wrong.

The queries file has five rows in batches of two (rows 1-2, 3-4, 5), of instructions of
different lengths (so a batch's padding depends on its rows), answered by the tiny VLA through a
router with random coefficients (its probabilities depend on the state) and a decoder whose
affordance head is set by hand. References: an uninterrupted run of the same command (the
answers, but their wall-clock ``timings`` and the folder they sit in); the files as they were
before the command ran.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from act.cli import main
from affprobe import faults
from affprobe.taxonomy import AFFORDANCES
from affprobe.umd import UMDDataset

INSTRUCTIONS = ("Slice the bread.", "Pour me some coffee please into the big mug.",
                "Hand me that.", "Could you cut this tomato into thin slices for the salad?",
                "Fill it.")
PARTIAL = ".answers.jsonl.partial"


def _random_router(loaded, hand_router, seed: int = 0):
    """A linear router whose coefficients are random, so every state routes differently."""
    rng = np.random.default_rng(seed)
    weights = {"coef": rng.normal(0.0, 0.5, (len(AFFORDANCES), loaded.hidden_size)),
               "intercept": np.zeros(len(AFFORDANCES))}
    return hand_router(loaded, "grasp", layer=2, weights=weights)


def argv_of(root: Path, model: Path, *extra: str) -> list[str]:
    """``affprobe act --queries`` over the world at ``root``, into ``root/out``."""
    return ["act", "--queries", str(root / "data" / "queries.csv"), "--vla", str(model),
            "--router", str(root / "router"), "--segmenter", str(root / "run"),
            "--batch-size", "2", "--tau", "0.3", "--out", str(root / "out"), *extra]


@pytest.fixture(scope="module")
def world(tmp_path_factory, tiny_loaded, tiny_model_dir, hand_router, biased_run, act_scenes,
          seg_cache):
    """A queries file (images and depth beside it), a router and a decoder run, and the
    uninterrupted run's ``out/`` with the write boundaries it crossed."""
    from probing.router import save_router

    root = tmp_path_factory.mktemp("act-world")
    data = root / "data"
    data.mkdir()
    frames = [UMDDataset(act_scenes).frames("test", [c])[0] for c in ("knife", "mug")]
    for frame in frames:
        shutil.copy(frame.rgb_path, data / frame.rgb_path.name)
        shutil.copy(frame.depth_path, data / frame.depth_path.name)
    rows = [f"{frames[i % 2].rgb_path.name},{text},"
            f"{frames[0].depth_path.name if i % 2 == 0 else ''}\n"
            for i, text in enumerate(INSTRUCTIONS)]
    (data / "queries.csv").write_text("image,instruction,depth\n" + "".join(rows))
    save_router(_random_router(tiny_loaded, hand_router), root / "router")
    shutil.copytree(biased_run("grasp"), root / "run")
    log = root / "boundaries.log"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("AFFPROBE_CACHE", str(seg_cache))
        mp.setenv(faults.LOG_ENV, str(log))
        faults.reset()
        assert main(argv_of(root, tiny_model_dir)) == 0
    faults.reset()
    return root, [line.split(" ", 1)[1] for line in log.read_text().splitlines()]


@pytest.fixture()
def copy(world, tmp_path):
    """A copy of the world the test may change, its finished ``out/`` as if it ran there (the
    paths its records hold rewritten)."""
    root = tmp_path / "w"
    shutil.copytree(world[0], root, ignore=shutil.ignore_patterns("boundaries.log"))
    for name in ("answers.jsonl", "run.json"):
        path = root / "out" / name
        path.write_text(path.read_text().replace(str(world[0]), str(root)))
    return root


def answers(root: Path) -> list[str]:
    """Each line of ``root/out/answers.jsonl`` without its ``timings``, ``root`` written
    ``ROOT``: what must equal the uninterrupted run's."""
    lines = (root / "out" / "answers.jsonl").read_text().splitlines()
    return [json.dumps({k: v for k, v in json.loads(line).items() if k != "timings"})
            .replace(str(root), "ROOT") for line in lines]


def one_line_error(capsys) -> str:
    """The one error line the command printed (a model's loading bar may precede it)."""
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("affprobe act")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.slow
def test_the_run_has_a_boundary_per_row_between_its_records(world):
    root, boundaries = world
    names = [Path(b).relative_to(root / "out").as_posix() for b in boundaries]
    assert names == ["run.json", *(f"overlays/{r:05d}.png" for r in range(1, 6)),
                     "answers.jsonl"]


@pytest.mark.slow
def test_a_resume_from_any_cut_of_the_partial_file_gives_the_uninterrupted_answers(
        world, copy, tiny_model_dir):
    """A killed run leaves a prefix of its lines (the OS keeps what was written, a torn last
    line included): at the end of each line, and 30 bytes before it. The rerun gives the
    uninterrupted answers, byte for byte but the timings, whichever row of a batch it stops
    at."""
    expected = answers(world[0])
    out = copy / "out"
    full = (out / "answers.jsonl").read_bytes()
    ends = [i + 1 for i, b in enumerate(full) if b == ord("\n")]
    for cut in sorted({*ends[:-1], *(e - 30 for e in ends)}):
        (out / "answers.jsonl").unlink()
        (out / PARTIAL).write_bytes(full[:cut])
        assert main(argv_of(copy, tiny_model_dir)) == 0, cut
        assert answers(copy) == expected, cut
        assert not (out / PARTIAL).exists()


def _run(argv: list[str]) -> int:
    return main(argv)


@pytest.mark.slow
def test_a_kill_at_every_write_boundary_loses_nothing_and_resumes_to_the_same_answers(
        world, copy, tiny_model_dir, forked, tmp_path):
    """``kill@n`` for every boundary of a rerun over the finished folder: the finished
    ``answers.jsonl`` is still there, whole, after the kill; the same command then gives the
    uninterrupted answers. Also from an empty folder, killed mid-batch (at row 2's overlay)."""
    expected = answers(world[0])
    argv = argv_of(copy, tiny_model_dir)
    finished = (copy / "out" / "answers.jsonl").read_bytes()
    for n in range(1, len(world[1]) + 1):
        assert forked(_run, argv, env={faults.ENV: f"kill@{n}"}) == -9, n
        assert (copy / "out" / "answers.jsonl").read_bytes() == finished, n
        assert main(argv) == 0, n
        assert answers(copy) == expected, n
        assert not (copy / "out" / PARTIAL).exists()
        finished = (copy / "out" / "answers.jsonl").read_bytes()
    shutil.rmtree(copy / "out")
    assert forked(_run, argv, env={faults.ENV: "kill@3"}) == -9
    assert len((copy / "out" / PARTIAL).read_text().splitlines()) == 1  # row 1 of batch 1-2
    assert main(argv) == 0
    assert answers(copy) == expected


@pytest.mark.slow
def test_a_rerun_whose_models_fail_to_load_keeps_the_finished_answers(copy, tiny_model_dir,
                                                                     capsys):
    out = copy / "out"
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    weights = copy / "run" / "best.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])  # truncated: the decoder cannot load
    capsys.readouterr()
    assert main(argv_of(copy, tiny_model_dir)) == 2
    assert "best.safetensors" in one_line_error(capsys)
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


@pytest.mark.slow
def test_one_query_and_a_queries_file_never_share_a_folder(copy, tiny_model_dir, capsys):
    """``act IMAGE INSTRUCTION --out`` into a queries folder, and ``act --queries`` into a
    one-query folder: refused in one line, the other's answers untouched."""
    out = copy / "out"
    before = (out / "answers.jsonl").read_bytes()
    image = next((copy / "data").glob("*_rgb.*"))
    single = ["act", str(image), "Cut it.", "--vla", str(tiny_model_dir), "--router",
              str(copy / "router"), "--segmenter", str(copy / "run")]
    capsys.readouterr()
    assert main([*single, "--out", str(out)]) == 2
    err = one_line_error(capsys)
    assert "answers.jsonl" in err and "--out" in err, err
    assert (out / "answers.jsonl").read_bytes() == before and not (out / "act.json").exists()
    assert main([*single, "--out", str(copy / "one")]) == 0
    act_json = (copy / "one" / "act.json").read_bytes()
    capsys.readouterr()
    argv = argv_of(copy, tiny_model_dir)
    argv[argv.index("--out") + 1] = str(copy / "one")
    assert main(argv) == 2
    assert "act.json" in one_line_error(capsys)
    assert (copy / "one" / "act.json").read_bytes() == act_json
    assert not (copy / "one" / "answers.jsonl").exists()


@pytest.mark.slow
def test_an_answered_query_is_replaced_only_with_overwrite(copy, tiny_model_dir, capsys):
    """A second ``act IMAGE INSTRUCTION --out`` into its own finished folder is refused in one
    line naming --overwrite, the first answer untouched; with --overwrite it is replaced.
    ``--overwrite`` with a queries file (which resumes) is refused before anything runs."""
    image = next((copy / "data").glob("*_rgb.*"))
    one = copy / "one"
    single = ["act", str(image), "Cut it.", "--vla", str(tiny_model_dir), "--router",
              str(copy / "router"), "--segmenter", str(copy / "run"), "--out", str(one),
              "--no-overlays"]
    assert main(single) == 0
    first = json.loads((one / "act.json").read_text())
    (one / "act.json").write_text(json.dumps({**first, "marker": 1}))
    capsys.readouterr()
    assert main([*single[:2], "Slice the bread.", *single[3:]]) == 2
    err = one_line_error(capsys)
    assert f"output folder {one} already holds" in err and "--overwrite" in err, err
    assert json.loads((one / "act.json").read_text())["marker"] == 1
    assert main([*single[:2], "Slice the bread.", *single[3:], "--overwrite"]) == 0
    again = json.loads((one / "act.json").read_text())
    assert "marker" not in again and again["instruction"] == "Slice the bread."
    before = (copy / "out" / "answers.jsonl").read_bytes()
    capsys.readouterr()
    assert main([*argv_of(copy, tiny_model_dir), "--overwrite"]) == 2
    assert "--overwrite does not apply to --queries" in one_line_error(capsys)
    assert (copy / "out" / "answers.jsonl").read_bytes() == before


def _refit_router(copy, tiny_loaded, hand_router, biased_run):
    from probing.router import save_router

    save_router(_random_router(tiny_loaded, hand_router, seed=1), copy / "router", overwrite=True)


def _replace_decoder(copy, tiny_loaded, hand_router, biased_run):
    shutil.copy(biased_run("cut") / "best.safetensors", copy / "run" / "best.safetensors")


def _redraw_image(copy, *_):
    from PIL import Image

    path = next((copy / "data").glob("mug*_rgb.*"))
    Image.open(path).transpose(Image.Transpose.FLIP_LEFT_RIGHT).save(path)


def _edit_csv(copy, *_):
    csv = copy / "data" / "queries.csv"
    csv.write_text(csv.read_text().replace("Fill it.", "Fill it up."))


@pytest.mark.slow
@pytest.mark.parametrize("change, named", [
    (_refit_router, "router.json"), (_replace_decoder, "best.safetensors"),
    (_redraw_image, "mug_"), (_edit_csv, "queries.csv"),
    ("--tau 0.4", "--tau was 0.3, now 0.4"), ("--top-k 2", "--top-k was 1, now 2"),
])
def test_a_resume_whose_inputs_changed_is_refused_naming_what_changed(
        copy, tiny_model_dir, tiny_loaded, hand_router, biased_run, capsys, change, named):
    """A killed run (two answers in the partial file), then a model refitted or replaced in
    place, an input file rewritten, or another setting: one line naming it, nothing touched;
    with the change undone, the run resumes."""
    out = copy / "out"
    lines = (out / "answers.jsonl").read_text().splitlines(keepends=True)
    (out / "answers.jsonl").unlink()
    (out / PARTIAL).write_text("".join(lines[:2]))
    saved = {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    extra = change.split() if isinstance(change, str) else []
    if not extra:
        change(copy, tiny_loaded, hand_router, biased_run)
    changed = {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    capsys.readouterr()
    assert main(argv_of(copy, tiny_model_dir, *extra)) == 2
    err = one_line_error(capsys)
    assert named in err and PARTIAL in err, err
    assert {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()} == changed
    for path, data in saved.items():
        path.write_bytes(data)
    assert main(argv_of(copy, tiny_model_dir)) == 0
    assert (out / "answers.jsonl").read_text().splitlines(keepends=True)[:2] == lines[:2]


BAD_NUMBERS = [
    ("--tau", "nan"), ("--tau", "2"), ("--tau", "-1"), ("--tau", "1"), ("--tau", "inf"),
    ("--batch-size", "0"), ("--top-k", "0"), ("--top-k", "8"),
    ("--intrinsics", "-525,525,320,240"), ("--intrinsics", "nan,525,320,240"),
    ("--intrinsics", "525,inf,320,240"), ("--intrinsics", "1e-300,1e-300,320,240"),
    ("--intrinsics", "0,0,0,0"), ("--intrinsics", "0.8,0.8,0.5,0.5"),
    ("--intrinsics", "525,525,nan,240"), ("--intrinsics", "525,525,320"),
    ("--intrinsics", "525,525,320,240,1"),
]


@pytest.mark.slow
@pytest.mark.parametrize("flag, value", BAD_NUMBERS)
def test_a_bad_number_is_one_line_naming_the_flag_and_nothing_is_written(
        copy, tiny_model_dir, capsys, flag, value):
    image = next((copy / "data").glob("knife*_rgb.*"))
    depth = next((copy / "data").glob("knife*_depth.*"))
    common = ["--vla", str(tiny_model_dir), "--router", str(copy / "router"), "--segmenter",
              str(copy / "run"), f"{flag}={value}"]
    for argv in (["act", str(image), "Cut it.", "--depth", str(depth), *common, "--out",
                  str(copy / "one")],
                 ["act", "--queries", str(copy / "data" / "queries.csv"), *common, "--out",
                  str(copy / "many")]):
        capsys.readouterr()
        assert main(argv) == 2, argv
        err = one_line_error(capsys)
        assert flag in err and "expected" in err, err
        assert not (copy / "one").exists() and not (copy / "many").exists()


def test_act_eval_checks_its_numbers_before_anything_else(tmp_path, capsys):
    """``act-eval --tau nan`` (and a batch size or frame count below 1): one line naming the
    flag, before the data, the router or the run are read."""
    argv = ["act-eval", "--vla", "tiny", "--router", str(tmp_path / "router"), "--segmenter",
            str(tmp_path / "run"), "--data", str(tmp_path / "data"), "--out",
            str(tmp_path / "eval")]
    for flag, value, expected in (("--tau", "nan", "finite"), ("--tau", "1", "(0, 1)"),
                                  ("--batch-size", "0", "[1, inf)"),
                                  ("--frames", "0", "whole number >= 1")):
        capsys.readouterr()
        assert main([*argv, f"{flag}={value}"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"affprobe act-eval: error: {flag}: expected") and expected in err
        assert len(err.splitlines()) == 1 and not (tmp_path / "eval").exists()


def test_act_and_segment_predict_agree_on_tau():
    """``act --tau`` is accepted exactly where ``segment predict --tau`` is."""
    from act.config import ActConfig, ModelsConfig
    from segmentation.config import PredictConfig

    def accepts(config) -> bool:
        try:
            config.validate()
        except ValueError:
            return False
        return True

    for tau in (math.nan, math.inf, -math.inf, -1.0, -1e-9, 0.0, 1e-9, 0.5, 0.999, 1.0, 2.0):
        act_ok = accepts(ActConfig(models=ModelsConfig(tau=tau)))
        assert act_ok == accepts(PredictConfig(tau=tau)), tau
        assert act_ok == (0.0 < tau < 1.0), tau


@pytest.mark.slow
def test_a_bad_input_file_is_named_before_the_models_load(copy, tmp_path, capsys):
    """A corrupt image, a depth of another size, a folder where an image belongs: one line
    naming the file (and its row), before the VLA loads; the VLA here could not load at all,
    so its error would come first otherwise."""
    broken = tmp_path / "broken-vla"
    broken.mkdir()
    (broken / "config.json").write_text("{")
    data = copy / "data"
    knife = next(data.glob("knife*_rgb.*"))
    knife_depth = next(data.glob("knife*_depth.*"))
    mug = next(data.glob("mug*_rgb.*"))
    csv = data / "queries.csv"
    text = csv.read_text()
    common = ["--vla", str(broken), "--router", str(copy / "router"), "--segmenter",
              str(copy / "run")]
    cases = []
    corrupt = data / "corrupt.png"
    corrupt.write_bytes(knife.read_bytes()[:200])
    cases.append((text.replace(f"{mug.name},", "corrupt.png,", 1), "row 2", "corrupt.png"))
    (data / "folder.png").mkdir()
    cases.append((text.replace(f"{mug.name},", "folder.png,", 1), "is a folder", "folder.png"))
    small = data / "small_depth.png"
    from PIL import Image

    Image.open(knife_depth).crop((0, 0, 10, 10)).save(small)
    cases.append((text.replace(knife_depth.name, small.name, 1), "expected a depth map",
                  "small_depth.png"))
    for rows, *named in cases:
        # A queries file's bad row is skipped, not fatal: named on the first line, before the
        # VLA loads (and here fails: exit 2, its error on the second line).
        csv.write_text(rows)
        capsys.readouterr()
        assert main(["act", "--queries", str(csv), *common, "--out", str(tmp_path / "o")]) == 2
        err = [line for line in capsys.readouterr().err.splitlines()
               if line.startswith("affprobe act")]
        assert len(err) == 2 and "config.json" in err[1], err
        err = err[0]
        assert all(n in err for n in named) and "config.json" not in err, err
        shutil.rmtree(tmp_path / "o", ignore_errors=True)
    singles = [([str(corrupt), "Cut it."], "corrupt.png"),
               ([str(data / "folder.png"), "Cut it."], "is a folder"),
               ([str(knife), "Cut it.", "--depth", str(small)], "small_depth.png"),
               ([str(knife), "Cut it.", "--depth", str(data)], "is a folder")]
    for args, named in singles:
        capsys.readouterr()
        assert main(["act", *args, *common, "--out", str(tmp_path / "o")]) == 2
        err = one_line_error(capsys)
        assert named in err and "config.json" not in err, err
    capsys.readouterr()
    assert main(["act", "--queries", str(data), *common, "--out", str(tmp_path / "o")]) == 2
    assert "is a folder" in one_line_error(capsys)
    assert not (tmp_path / "o").exists()
