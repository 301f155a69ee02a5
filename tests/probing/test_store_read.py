"""Reading a states file once: its SHA-256 checked in the pass that reads it (``read_states``),
and the sweep fitting nothing on a file whose digest fails and writing no result."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from affprobe.errors import CorruptFileError, one_line
from probing.config import SweepConfig
from probing.layer_sweep import sweep
from probing.store import memmap_states, open_store


def overwrite(path: Path, offset: int, data: bytes) -> None:
    with open(path, "r+b") as fh:
        fh.seek(offset)
        fh.write(data)


def test_read_states_is_the_stored_tensor_and_refuses_one_altered_byte(tmp_path, planted):
    store = planted.store(tmp_path / "store")
    for condition in store.conditions:
        read = store.read_states(condition)
        assert read.flags.writeable and read.dtype == np.float32
        np.testing.assert_array_equal(read, memmap_states(store.states_file(condition)))
    file = store.states_file("image_only")
    overwrite(file, file.stat().st_size - 3, b"\x7f")  # the last value's bytes, not the header
    with pytest.raises(CorruptFileError) as err:
        open_store(store.path).read_states("image_only")
    line = one_line(err.value)
    assert line.startswith(f"{file}: its SHA-256 differs from the one {store.path}/manifest.json")
    assert "probe extract" in line
    open_store(store.path).read_states("full")  # the other files are intact
    # A store written without digests (another tool's) gets the structural check only.
    manifest = json.loads((store.path / "manifest.json").read_text())
    del manifest["files"], manifest["record_sha256"]
    (store.path / "manifest.json").write_text(json.dumps(manifest))
    np.testing.assert_array_equal(open_store(store.path).read_states("image_only"),
                                  memmap_states(file))


def test_the_sweep_fits_nothing_on_a_damaged_states_file_and_writes_no_result(tmp_path, planted):
    """NaN written into the last condition's states: a sweep that fitted on the file before its
    digest were checked would stop at the NaN (another error); this one names the digest."""
    store = planted.store(tmp_path / "store")
    config = SweepConfig(seeds=(41,), layers="1:2", bootstrap=0, permutations=0)
    file = store.states_file("image_only")
    header = memmap_states(file).offset
    overwrite(file, header + 4 * 16, np.full(16, np.nan, np.float32).tobytes())  # a whole row
    damaged = open_store(store.path)
    assert np.isnan(damaged.states("image_only")).any()
    out = tmp_path / "sweep"
    with pytest.raises(CorruptFileError) as err:
        sweep([damaged], out, config, progress=False)
    line = one_line(err.value)
    assert line.startswith(f"{file}: its SHA-256 differs") and "NaN" not in line
    assert not out.exists()  # no table, no run.json: the folder it created is removed
    # The same sweep on the intact store runs: the damage alone was refused.
    intact = tmp_path / "intact"
    planted.store(intact)
    shutil.rmtree(tmp_path / "store")
    result = sweep([open_store(intact)], out, config, progress=False)
    assert set(result.results.condition) == {"full", "instruction_only", "image_only"}
    assert (out / "results.csv").exists()
