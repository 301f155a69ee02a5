"""Every record checked as a whole: a store's manifest, a sweep's tables and run record, a
router's ``router.json`` and weights, and every number a user types. Each tampering or bad value
is one line naming the file (or flag) and exit 2, with nothing written or deleted."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from affprobe.errors import one_line
from affprobe.runfolder import LOCK_FILE
from probing.cli import main
from probing.config import RouterConfig, SweepConfig
from probing.extract.plan import PARTIAL_DIR, PLAN_FILE, check_existing
from probing.layer_sweep import sweep
from probing.record_checks import SEAL_KEY, seal
from probing.router import WEIGHTS_FILE, fit_router, load_router
from probing.store import data_record, file_record, open_store, save_store, seal_manifest

SWEEP = ["--seeds", "41,42", "--layers", "1:3", "--bootstrap", "0", "--permutations", "0"]


@pytest.fixture(scope="module")
def store(tmp_path_factory, planted):
    """A planted store (model ``A``) the tests copy before they tamper with it."""
    return planted.store(tmp_path_factory.mktemp("records") / "store", config_hash="config-of-A",
                         weights_fingerprint="sha256:weights-of-A", pooling="last").path


def copy_of(folder: Path, where: Path) -> Path:
    shutil.copytree(folder, where)
    return where


def rewrite(path: Path, edit, reseal=None) -> None:
    """Edit a JSON file in place; ``reseal`` recomputes its digest (a tamperer who knows how)."""
    record = json.loads(path.read_text())
    edit(record)
    path.write_text(json.dumps(reseal(record) if reseal else record))


def one_error(capsys, prog: str) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"probe {prog}: error: "), err
    return err


# --- The store's manifest ------------------------------------------------------------------


def _drop_full(m):
    del m["files"]["full.safetensors"]


def _edit_files(value):
    def edit(m):
        m["files"] = value
    return edit


@pytest.mark.parametrize(("harm", "message"), [
    # one files entry removed: the SHA-256 checks are not switched off, the seal says so
    (lambda s: rewrite(s / "manifest.json", _drop_full),
     r"manifest.json: its entries differ from the digest it records \(record_sha256\)"),
    # ... nor when the tamperer reseals: the entry is missing
    (lambda s: rewrite(s / "manifest.json", _drop_full, seal_manifest),
     r"manifest.json: 'files' has no entry for full.safetensors"),
    (lambda s: rewrite(s / "manifest.json", _edit_files([]), seal_manifest),
     r"manifest.json: field files is a list; expected an object"),
    (lambda s: rewrite(s / "manifest.json", lambda m: m.pop(SEAL_KEY)),
     r"manifest.json: records no digest of itself \(record_sha256\)"),
    (lambda s: rewrite(s / "manifest.json", lambda m: m.update(pooling="mean")),
     r"manifest.json: its entries differ from the digest it records"),
    # malformed values: one line naming the file and the entry, never a traceback
    (lambda s: rewrite(s / "manifest.json", lambda m: m.update(conditions="full")),
     r"manifest.json: field conditions is a string \('full'\); expected a list"),
    (lambda s: rewrite(s / "manifest.json", lambda m: m.update(num_layers="5"), seal_manifest),
     r"manifest.json: field num_layers is a string \('5'\); expected an integer"),
    (lambda s: rewrite(s / "manifest.json",
                       lambda m: m["files"].update({"full.safetensors": {"bytes": 5}}),
                       seal_manifest),
     r'manifest.json: field files\["full.safetensors"\].sha256 is missing; expected a string'),
    (lambda s: rewrite(s / "manifest.json", lambda m: m.update(conditions=["full", "full"])),
     r"manifest.json: conditions\[1\] is 'full'; expected each of"),
    # the folder's states files are exactly the manifest's conditions
    (lambda s: (s / "full.safetensors").unlink(),
     r"full.safetensors is missing: .*manifest.json lists condition 'full'"),
    (lambda s: shutil.copy(s / "image_only.safetensors", s / "mismatched.safetensors"),
     r"mismatched.safetensors: a states file .*manifest.json does not list"),
])
def test_a_tampered_or_incomplete_manifest_is_refused_before_any_probe(
        store, tmp_path, capsys, harm, message):
    copy = copy_of(store, tmp_path / "store")
    harm(copy)
    before = sorted(p.name for p in copy.iterdir())
    out = tmp_path / "sweep"
    assert main(["sweep", "--store", str(copy), "--out", str(out), *SWEEP]) == 2
    err = one_error(capsys, "sweep")
    assert str(copy) in err
    assert re.search(message, err), err
    assert not out.exists()  # the folder it created is removed again
    assert sorted(p.name for p in copy.iterdir()) == before  # nothing swept away


def test_an_edited_manifest_is_not_resumed_or_added_to(store, tmp_path):
    """`probe extract` reads which files a store holds from its manifest: an edited one (here
    another model's config hash, so its states would mix with the new model's) is refused."""
    copy = copy_of(store, tmp_path / "store")
    manifest = json.loads((copy / "manifest.json").read_text())
    assert check_existing(copy, manifest) == ["full", "instruction_only", "image_only"]
    rewrite(copy / "manifest.json", lambda m: m.update(config_hash="another model"))
    with pytest.raises(ValueError, match="its entries differ from the digest it records"):
        check_existing(copy, {**manifest, "config_hash": "another model"})
    # a malformed plan of a partial run is named, not a traceback
    copy = copy_of(store, tmp_path / "partial")
    (copy / PARTIAL_DIR).mkdir()
    (copy / PARTIAL_DIR / PLAN_FILE).write_text(json.dumps({"manifest": [], "conditions": []}))
    with pytest.raises(ValueError) as err:
        check_existing(copy, manifest)
    line = one_line(err.value)
    assert line.startswith(f"{copy / PARTIAL_DIR / PLAN_FILE}: ") and "\n" not in line
    assert "field manifest is a list; expected an object" in line


# --- A sweep's tables ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def swept(store, tmp_path_factory):
    out = tmp_path_factory.mktemp("swept") / "sweep"
    config = SweepConfig(seeds=(41, 42), layers="1:3", bootstrap=0, permutations=0)
    sweep([store], out, config, progress=False)
    return out


def edit_table(folder: Path, name: str, edit) -> None:
    """Edit ``name``.csv's lines, then update ``run.json``'s table digests and reseal it: what
    a tamperer who knows the formats does."""
    path = folder / f"{name}.csv"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(edit(lines)) + "\n")
    rewrite(folder / "run.json",
            lambda r: r["tables"].update({path.name: data_record(path.read_bytes())}), seal)


def _set(lines, line: int, column: int, value: str) -> list[str]:
    cells = lines[line - 1].split(",")
    cells[column] = value
    return [*lines[: line - 1], ",".join(cells), *lines[line:]]


def _first(lines, *cells) -> int:
    """The line number of the first line holding ``cells`` in order (the header is line 1)."""
    return next(i + 1 for i, line in enumerate(lines) if ",".join(cells) in line)


def _summary_accuracy(value: str):
    def edit(lines):
        line = _first(lines, "A,full,1,linear,accuracy")
        for column in (5, 8, 9):  # mean, seed_41, seed_42
            lines = _set(lines, line, column, value)
        return lines
    return edit


@pytest.mark.parametrize(("name", "edit", "message"), [
    ("results", lambda ls: _set(ls, _first(ls, "A,full,1,linear,41,accuracy"), 6, "7.5"),
     r"results.csv line 2: accuracy 7.5 is outside \[0, 1\]"),
    ("results", lambda ls: _set(ls, _first(ls, "A,full,1,linear,41,accuracy"), 6, "nan"),
     r"results.csv line 2: value is 'nan'; expected a finite number"),
    ("results", lambda ls: _set(ls, _first(ls, "A,full,1,linear,41,accuracy"), 6, ""),
     r"results.csv line 2: value is empty; expected a finite number"),
    ("results", lambda ls: [*ls, ls[1]],
     r"results.csv line \d+: repeats the row of line 2 \(A, full, 1, linear, 41, accuracy"),
    ("results", lambda ls: [ls[0], *ls[2:]],  # a row gone: every expected key present
     r"results.csv lacks 1 of the rows its sweep ran \(first: A, full, linear, 1, 41\)"),
    ("results", lambda ls: [line for line in ls if "41,macro_f1" not in line],
     r"results.csv has no macro_f1 row for A, full, linear, 1, 41"),
    ("results", lambda ls: [*ls, ls[1].replace(",1,linear,", ",4,linear,")],
     r"results.csv holds 1 row\(s\) of what its sweep did not run \(first: A, full, linear, 4"),
    ("summary", _summary_accuracy("7.5"), r"summary.csv line 2: accuracy seed_41 7.5 is "
                                          r"outside \[0, 1\]"),
    ("summary", _summary_accuracy("nan"), r"summary.csv line 2: seed_41 is 'nan'; expected a "
                                          r"finite number"),
    ("summary", _summary_accuracy("0.5"),  # in range, but not what the results hold
     r"summary.csv line 2: seed_41 0.5 differs from results.csv's value"),
    ("summary", lambda ls: [*ls, ls[1]], r"summary.csv line \d+: repeats the row of line 2"),
    ("delta", lambda ls: _set(ls, 2, 3, "7.5"), r"delta.csv line 2: mean 7.5 is outside "
                                                r"\[-1, 1\]"),
    ("delta", lambda ls: _set(ls, 2, 7, "0.5"), r"delta.csv line 2: p_value is 0.5, but the "
                                                r"sweep ran no permutations"),
])
def test_an_edited_sweep_table_is_refused_by_file_line_and_value(
        swept, tmp_path, capsys, name, edit, message):
    folder = copy_of(swept, tmp_path / "sweep")
    edit_table(folder, name, edit)
    out = tmp_path / "report"
    assert main(["report", "--results", str(folder), "--out", str(out)]) == 2
    err = one_error(capsys, "report")
    assert f"{folder}/{name}.csv" in err and f"probe sweep` again with --out {folder}" in err
    assert re.search(message, err), err
    assert not out.exists()


def test_an_edited_sweep_record_is_refused(swept, tmp_path, capsys):
    folder = copy_of(swept, tmp_path / "sweep")
    rewrite(folder / "run.json", lambda r: r["config"].update(split="instance"))
    out = tmp_path / "report"
    assert main(["report", "--results", str(folder), "--out", str(out)]) == 2
    assert (f"{folder}/run.json: its entries differ from the digest it records"
            in one_error(capsys, "report"))
    rewrite(folder / "run.json", lambda r: r["config"].update(seeds=["41", 42]), seal)
    assert main(["report", "--results", str(folder), "--out", str(out)]) == 2
    assert ("run.json: field config.seeds[0] is a string ('41'); expected an integer in "
            "[0, inf)") in one_error(capsys, "report")
    assert not out.exists()
    assert main(["report", "--results", str(swept), "--out", str(out)]) == 0  # the original


def test_a_sweep_redone_with_a_changed_store_holds_the_new_stores_results_alone(
        tmp_path, planted, capsys):
    """A sweep rerun into its folder recomputes everything from the stores as they are now and
    records each store's manifest digest: it never mixes results of two versions of a store."""
    first = planted.store(tmp_path / "store")
    out = tmp_path / "sweep"
    argv = ["sweep", "--store", str(first.path), "--out", str(out), *SWEEP]
    assert main(argv) == 0
    old = json.loads((out / "run.json").read_text())["stores"][0]["record_sha256"]
    assert old == first.digest
    changed = planted.store(tmp_path / "store", full={2: planted.IDENTITY})  # re-extracted
    assert changed.digest != old
    assert main([*argv, "--overwrite"]) == 0
    fresh = tmp_path / "fresh"
    assert main(["sweep", "--store", str(changed.path), "--out", str(fresh), *SWEEP]) == 0
    capsys.readouterr()
    for name in ("results.csv", "summary.csv", "delta.csv"):
        assert (out / name).read_bytes() == (fresh / name).read_bytes()
    assert json.loads((out / "run.json").read_text())["stores"][0]["record_sha256"] == (
        changed.digest)


# --- The router ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def router(store, tmp_path_factory):
    folder = tmp_path_factory.mktemp("router") / "router"
    fit_router(store, folder, RouterConfig(layer="1"))
    return folder


def _swap_classes(record):
    record["classes"][:2] = record["classes"][1::-1]
    record["class_ids"][:2] = record["class_ids"][1::-1]


@pytest.mark.parametrize(("edit", "message"), [
    (_swap_classes, "its entries differ from the digest it records"),
    (lambda r: r.update(layer=r["layer"] + 1), "its entries differ from the digest it records"),
    (lambda r: r.update(pooling="mean"), "its entries differ from the digest it records"),
    (lambda r: r.pop(SEAL_KEY), r"records no digest of itself \(record_sha256\)"),
    (lambda r: r.update(layer="1"), r"field layer is a string \('1'\); expected an integer"),
    (lambda r: r.update(classes="grasp"),
     r"field classes is a string \('grasp'\); expected a list"),
    (lambda r: r.pop("files"), "field files is missing; expected an object"),
])
def test_an_edited_router_json_is_refused_on_load(router, tmp_path, edit, message):
    folder = copy_of(router, tmp_path / "router")
    rewrite(folder / "router.json", edit)
    with pytest.raises(ValueError) as err:
        load_router(folder)
    line = one_line(err.value)
    assert line.startswith(f"{folder / 'router.json'}: ") and "\n" not in line, line
    assert re.search(message, line), line
    assert "probe router" in line


def _tensors(name: str, value):
    def edit(tensors):
        tensors[name] = value(tensors[name])
    return edit


@pytest.mark.parametrize(("edit", "message"), [
    (_tensors("coef", lambda t: np.where(np.arange(t.size).reshape(t.shape) == 3, np.nan, t)),
     "coef holds NaN or infinite values"),
    (_tensors("intercept", lambda t: t.astype(np.int64)), "intercept has dtype int64; expected "
                                                          "floating-point weights"),
    (_tensors("scale", lambda t: np.where(np.arange(t.size) == 0, 0.0, t)),
     r"scale holds 0; expected every entry > 0"),
    (_tensors("scale", lambda t: -t), r"scale holds -[\d.]+; expected every entry > 0"),
    (_tensors("scale", lambda t: np.full_like(t, np.nan)), "scale holds NaN or infinite"),
    (lambda tensors: tensors.update(extra=np.zeros(2)), "holds the tensors"),
])
def test_router_weights_that_would_give_nan_or_meaningless_probabilities_are_refused(
        router, tmp_path, edit, message):
    """The weights rewritten and their digests updated in a resealed router.json: the values
    themselves are checked on load."""
    from safetensors.numpy import load_file, save_file

    folder = copy_of(router, tmp_path / "router")
    tensors = load_file(folder / WEIGHTS_FILE)
    edit(tensors)
    save_file(tensors, str(folder / WEIGHTS_FILE))

    def update(record):
        record["files"][WEIGHTS_FILE] = file_record(folder / WEIGHTS_FILE)
    rewrite(folder / "router.json", update, seal)
    with pytest.raises(ValueError) as err:
        load_router(folder)
    line = one_line(err.value)
    assert line.startswith(f"{folder / WEIGHTS_FILE}") and "\n" not in line, line
    assert re.search(message, line), line


def test_a_router_redo_on_a_damaged_store_leaves_the_router_folder_as_it_was(
        router, store, tmp_path, capsys):
    folder = copy_of(router, tmp_path / "router")
    damaged = copy_of(store, tmp_path / "store")
    with open(damaged / "full.safetensors", "r+b") as fh:
        fh.seek(5_000)
        fh.write(b"\x01")
    def records():
        return {p.name: p.read_bytes() for p in folder.iterdir() if p.name != LOCK_FILE}

    before = records()
    argv = ["router", "--store", str(damaged), "--out", str(folder), "--layer", "2",
            "--overwrite"]
    assert main(argv) == 2
    err = one_error(capsys, "router")
    assert f"{damaged}/full.safetensors: its SHA-256 differs" in err
    assert records() == before
    load_router(folder)  # still the router it was


# --- Numbers a user types ------------------------------------------------------------------


@pytest.mark.parametrize(("flags", "message"), [
    (["--linear-c", "nan"], "--linear-c: expected a finite number, got nan"),
    (["--linear-c", "inf"], "--linear-c: expected a finite number, got inf"),
    (["--probes", "mlp", "--mlp-lr", "nan"], "--mlp-lr: expected a finite number, got nan"),
    (["--probes", "mlp", "--mlp-lr", "50"], r"--mlp-lr: expected a number in \(0, 10\], got 50.0"),
    (["--probes", "mlp", "--mlp-alpha", "-1"],
     r"--mlp-alpha: expected a number in \[0, inf\), got -1.0"),
    (["--linear-tol", "0"], r"--linear-tol: expected a number in \(0, inf\), got 0.0"),
    (["--seeds", "41,-1"], r"--seeds: expected a number in \[0, 4294967295\], got -1"),
    (["--permutations", "-5"], r"--permutations: expected a number in \[0, inf\), got -5"),
    (["--probes", "mlp", "--mlp-patience", "0"],
     r"--mlp-patience: expected a number in \[1, inf\), got 0"),
])
def test_a_bad_number_for_a_sweep_is_one_line_naming_the_flag(store, tmp_path, capsys, flags,
                                                              message):
    out = tmp_path / "sweep"
    argv = ["sweep", "--store", str(store), "--out", str(out), "--seeds", "41", *flags]
    assert main(argv) == 2
    assert re.search(message, one_error(capsys, "sweep"))
    assert not out.exists()


@pytest.mark.parametrize(("flags", "message"), [
    (["--linear-c", "nan"], "--linear-c: expected a finite number, got nan"),
    (["--probe", "mlp", "--mlp-lr", "nan"], "--mlp-lr: expected a finite number, got nan"),
    (["--seed", "-1"], r"--seed: expected a number in \[0, 4294967295\], got -1"),
    (["--layer", "best", "--validation-seeds", "1,-2"],
     r"--validation-seeds: expected a number in \[0, inf\)"),
])
def test_a_bad_number_for_a_router_is_one_line_naming_the_flag(store, tmp_path, capsys, flags,
                                                               message):
    out = tmp_path / "router"
    argv = ["router", "--store", str(store), "--out", str(out), "--layer", "1", *flags]
    assert main(argv) == 2
    assert re.search(message, one_error(capsys, "router"))
    assert not out.exists()


def test_a_bad_number_for_an_extraction_or_the_prompt_check_is_one_line(tmp_path, capsys):
    out = tmp_path / "store"
    assert main(["extract", "--model", "tiny", "--out", str(out), "--per-category", "0"]) == 2
    assert "--per-category: expected a number in [1, inf), got 0" in one_error(capsys, "extract")
    assert not out.exists()
    for value in ("nan", "1.5", "-0.1"):
        with pytest.raises(SystemExit) as exit_code:
            main(["prompts", "--max-overlap", value])
        assert exit_code.value.code == 2
        err = capsys.readouterr().err
        assert f"--max-overlap: expected a number in [0, 1], got {value}" in err, err


def test_a_store_written_elsewhere_still_opens_and_sweeps(store, tmp_path, planted):
    """What another tool writes (no digests at all) is still read, with the structural check."""
    copy = copy_of(store, tmp_path / "foreign")
    rewrite(copy / "manifest.json", lambda m: (m.pop("files"), m.pop(SEAL_KEY)))
    assert open_store(copy).digest is None
    config = SweepConfig(seeds=(41,), layers="1", bootstrap=0, permutations=0)
    assert sweep([copy], None, config, progress=False).runs[0]["stores"][0]["record_sha256"] is None
    index = planted.index()
    written = save_store(tmp_path / "saved", {"model": "B", "prompt_set_hash": "p1",
                                              "image_set_hash": "i1"},
                         index, {"full": planted.states(index, {}, 0)})
    assert written.digest == json.loads((written.path / "manifest.json").read_text())[SEAL_KEY]


def test_a_prompt_set_that_is_not_text_is_one_line_naming_it(tmp_path, capsys):
    for name in ("set.jsonl", "set.csv"):
        path = tmp_path / name
        path.write_bytes(b'{"id": "\xff\xfe"}\n')
        assert main(["prompts", "--file", str(path)]) == 2
        assert f"{path}: not UTF-8 text (invalid start byte at byte" in one_error(capsys, "prompts")
