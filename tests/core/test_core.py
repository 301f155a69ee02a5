"""The shared core: taxonomy invariants, atomic writes, run metadata, offline checkpoint lookup."""

from __future__ import annotations

import json
import os

import pytest

from affprobe import taxonomy
from affprobe.checkpoints import CheckpointNotFoundError, resolve_checkpoint
from affprobe.io import atomic_path, sha256_json, write_json, write_run_info


def test_taxonomy_matches_umd_ids_and_the_paper() -> None:
    assert [taxonomy.AFFORDANCE_IDS[a] for a in taxonomy.AFFORDANCES] == list(range(1, 8))
    assert taxonomy.AFFORDANCE_IDS["wrap-grasp"] == 7 and taxonomy.AFFORDANCE_IDS["cut"] == 2
    assert len(taxonomy.CATEGORIES) == 17 and len(taxonomy.PAIRS) == 34
    assert len(set(taxonomy.PAIRS)) == 34
    # The paper's mug example: wrap-grasp, contain and grasp at once.
    assert set(taxonomy.CATEGORY_AFFORDANCES["mug"]) == {"grasp", "contain", "wrap-grasp"}
    # Every affordance is used by some category, and every pair names known entries.
    assert {a for _, a in taxonomy.PAIRS} == set(taxonomy.AFFORDANCES)
    with pytest.raises(ValueError, match="'slice'.*grasp, cut"):
        taxonomy.affordance_id("slice")
    with pytest.raises(ValueError, match="'fork'"):
        taxonomy.check_category("fork")


def test_atomic_path_leaves_nothing_behind_on_failure(tmp_path) -> None:
    target = tmp_path / "out.json"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]
    write_json(target, {"a": (1, 2)})
    assert json.loads(target.read_text()) == {"a": [1, 2]}
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask


def test_run_info_records_config_and_versions(tmp_path) -> None:
    from dataclasses import dataclass

    @dataclass
    class Config:
        seed: int = 41
        out: str = "x"

    info = json.loads(write_run_info(tmp_path, Config(), note="n").read_text())
    assert info["config"] == {"seed": 41, "out": "x"} and info["note"] == "n"
    assert {"python", "torch", "numpy"} <= set(info["versions"])
    assert sha256_json(Config()) == sha256_json({"seed": 41, "out": "x"})
    assert sha256_json(Config(seed=42)) != sha256_json(Config())


def test_resolve_checkpoint_local_folder_and_subfolder(tmp_path) -> None:
    (tmp_path / "psi0" / "ckpt").mkdir(parents=True)
    assert resolve_checkpoint(tmp_path) == tmp_path
    assert resolve_checkpoint(tmp_path, subfolder="psi0/ckpt") == tmp_path / "psi0" / "ckpt"


def test_resolve_checkpoint_missing_names_places_hub_id_and_flag(tmp_path) -> None:
    with pytest.raises(CheckpointNotFoundError) as err:
        resolve_checkpoint("nobody/no-such-model", cache_dir=tmp_path, what="model")
    text = str(err.value)
    assert "local folder nobody/no-such-model" in text
    assert str(tmp_path) in text and "Hub id: nobody/no-such-model" in text
    assert "--allow-download" in text
    with pytest.raises(CheckpointNotFoundError, match="not of the form owner/name"):
        resolve_checkpoint(tmp_path / "absent")


def test_resolve_checkpoint_finds_the_local_hub_cache(tmp_path) -> None:
    repo = tmp_path / "models--owner--model"
    snapshot = repo / "snapshots" / ("a" * 40)
    (snapshot / "sub").mkdir(parents=True)
    (snapshot / "sub" / "config.json").write_text("{}")
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text("a" * 40)
    found = resolve_checkpoint("owner/model", subfolder="sub", cache_dir=tmp_path)
    assert found == snapshot / "sub"
    with pytest.raises(CheckpointNotFoundError, match="subfolder 'other'"):
        resolve_checkpoint("owner/model", subfolder="other", cache_dir=tmp_path)
