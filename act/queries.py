"""``affprobe act --queries FILE.csv --out DIR``: every readable row of a queries file answered.

The CSV has the columns ``image, instruction`` and optionally ``depth`` (relative paths are read
from the CSV's folder). ``answers.jsonl`` holds one record per answered row, in the file's order
(``row`` is the 1-based data row), and ``overlays/<row>.png`` each row's overlay. What it
guarantees:

- **Checked before anything is loaded; bad rows skipped, never fatal.** The settings, the
  router and the decoder run, and the file's columns are checked first (a failure: one line,
  exit 2). Then every row: an empty image or instruction, a missing image or depth file, a
  folder where a file belongs, a file that does not decode, a depth of another size. Such a row
  is not answered: a one-line warning on stderr names the first before a model loads, every
  other row is answered, and ``failures.csv`` (``row, image, error``) lists every failed row
  (written only when some failed; :class:`QueriesOutcome`). The models load before anything in
  the folder is cut or rewritten; a finished ``answers.jsonl`` is never deleted, only replaced
  by its complete successor. A folder holding one query's ``act.json`` is refused.
- **Written aside, renamed at the end.** Each answer is appended to ``.answers.jsonl.partial``
  (flushed to the OS line by line, to the disk batch by batch); the complete file is renamed
  onto ``answers.jsonl``.
- **Resumed by contents.** ``run.json`` records ``inputs`` (:func:`act.inputs.input_record`):
  the digests of the queries file, of each image and depth file (None for a missing one), of
  the router and of the decoder's weights, the VLA the router was fitted on, and the settings
  (not paths: a moved or copied set resumes). A rerun over a partial file continues it only if
  every one still matches; otherwise it is refused in one line naming what changed, and
  nothing is touched. Over a finished ``answers.jsonl`` (no partial file), the same command
  answers every row anew.
- **The same batches.** Batch ``k`` is always the answerable rows ``k*B+1 .. (k+1)*B``
  (``B``: ``--batch-size``; failed rows left out). A resume keeps every complete line of the
  partial file (a torn last line is cut off) and restarts at the batch of the first missing
  row, which runs whole through the VLA again, its rows already written included: every answer
  comes from the batch an uninterrupted run gives it, and the file is the uninterrupted run's,
  bit for bit but the ``timings``.
"""

from __future__ import annotations

import csv
import io
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from act.actor import Actor, Query
from act.answer import ANSWERS, PARTIAL, check_folder_use, check_parts, load_actor, record
from act.config import ActConfig
from act.inputs import (
    InputsChangedError,
    check_input_file,
    first_change,
    input_record,
    query_file_errors,
)
from affprobe.io import commit, fsync_path, write_text
from affprobe.kinds import AFFPROBE_ACT
from affprobe.runfolder import mark_folder, output_folder, read_run_record
from segmentation.evaluate import write_rgb_png

COLUMNS = "image, instruction[, depth]"
#: The rows that could not be answered: ``row, image, error`` (written only when some failed).
FAILURES = "failures.csv"


@dataclass(frozen=True)
class RowFailure:
    """A row of a queries file that cannot be answered: its 1-based row, its image (as the
    answers name it) and why."""

    row: int
    image: str
    error: str
    kind: type[Exception] = ValueError


@dataclass
class QueriesOutcome:
    """What ``act --queries`` wrote: the answers, and the rows that failed (``failures.csv``
    when any did)."""

    answers: Path
    rows: int
    failures: list[RowFailure]
    failures_file: Path | None
    no_point: int = 0  # answers whose packets have no 3-D point (no --intrinsics, not 4:3)

    def summary(self) -> str:
        """One line: how many rows were answered, where the answers and failures are."""
        answered = self.rows - len(self.failures)
        line = f"answered {answered} of {self.rows} rows: {self.answers}"
        if self.failures:
            line += f"; {len(self.failures)} failed, listed in {self.failures_file}"
        return line


def read_query_rows(path: str | os.PathLike[str]) -> tuple[dict[int, Query], list[RowFailure]]:
    """The rows of a queries CSV (``image, instruction[, depth]``) by 1-based row, and the rows
    that cannot be read (an empty image or instruction, a missing file, a folder). A file that
    is not a queries CSV (missing, a folder, other columns, no rows) is one error."""
    path = check_input_file(path, "queries file", f"a CSV with the columns {COLUMNS}")
    rows: dict[int, Query] = {}
    failures: list[RowFailure] = []
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        columns = [c.strip() for c in reader.fieldnames or []]
        missing = [c for c in ("image", "instruction") if c not in columns]
        extra = [c for c in columns if c not in ("image", "instruction", "depth")]
        if missing or extra:
            raise ValueError(f"{path}: expected the columns {COLUMNS}; got "
                             f"{', '.join(columns) or 'none'}")
        for row, values in enumerate(reader, start=1):
            values = {k.strip(): (v or "").strip() for k, v in values.items() if k is not None}
            if not values.get("image") or not values.get("instruction"):
                failures.append(RowFailure(row, values.get("image", ""), "the image and the "
                                           "instruction must not be empty"))
                continue
            image = path.parent / values["image"]
            depth = path.parent / values["depth"] if values.get("depth") else None
            rows[row] = Query(image, values["instruction"], depth)
            try:
                check_input_file(image, "image", "an image file")
                if depth is not None:
                    check_input_file(depth, "depth file", "a depth file")
            except (ValueError, OSError) as err:
                failures.append(RowFailure(row, str(image), str(err), type(err)))
    if not rows and not failures:
        raise ValueError(f"{path}: no queries (only a header); expected one row per query")
    return rows, failures


def read_queries(path: str | os.PathLike[str]) -> list[Query]:
    """The rows of a queries CSV, each checked: the first row that cannot be read is one error
    naming the file and the row (:func:`read_query_rows` lists them all instead)."""
    rows, failures = read_query_rows(path)
    if failures:
        first = failures[0]
        raise first.kind(f"{path} row {first.row}: {first.error}")
    return list(rows.values())


def write_failures(path: Path, failures: Sequence[RowFailure]) -> Path:
    """``failures.csv``: ``row, image, error``, one line per failed row, in row order."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["row", "image", "error"])
    for failure in sorted(failures, key=lambda f: f.row):
        writer.writerow([failure.row, failure.image, failure.error])
    return write_text(path, buffer.getvalue())


def complete_lines(partial: Path, rows: Sequence[int]) -> list[int]:
    """The byte offset after each complete answer at the start of ``partial``: a JSON line
    whose ``row`` is the next of ``rows`` (the rows answered, in order); a torn or foreign line
    ends them."""
    if not partial.is_file():
        return []
    ends: list[int] = []
    offset = 0
    for line in partial.read_bytes().splitlines(keepends=True):
        if not line.endswith(b"\n") or len(ends) == len(rows):
            break
        try:
            answer = json.loads(line)
        except ValueError:
            break
        if not isinstance(answer, dict) or answer.get("row") != rows[len(ends)]:
            break
        offset += len(line)
        ends.append(offset)
    return ends


def resume_point(partial: Path, rows: Sequence[int]) -> int:
    """Cut a torn or foreign tail off ``partial``; returns how many answers it keeps."""
    ends = complete_lines(partial, rows)
    size = ends[-1] if ends else 0
    if partial.is_file() and partial.stat().st_size != size:
        with partial.open("r+b") as fh:
            fh.truncate(size)
    return len(ends)


def check_resume(partial: Path, previous: dict[str, Any] | None, inputs: dict[str, Any],
                 rows: Sequence[int]) -> None:
    """Refuse to continue ``partial`` (answers to ``rows``) when what its answers came from is
    not ``inputs``."""
    if not partial.is_file():
        return
    recorded = (previous or {}).get("inputs")
    if isinstance(recorded, dict):
        why = first_change(recorded, inputs)
    else:
        why = "its run.json records no digests of the inputs they came from"
    if why is None:
        return
    done = len(complete_lines(partial, rows))
    raise InputsChangedError(
        f"{partial} holds {done} answers of an unfinished run, but {why}; restore what changed "
        f"and run the same command again to continue, or delete {partial} to answer every row "
        "with what is there now")


def _answer_rows(actor: Actor, config: ActConfig, rows: Sequence[tuple[int, Query]],
                 start: int, partial: Path, folder: Path) -> int:
    """Answer ``rows[start:]``, appending to ``partial``; a batch begun before ``start`` runs
    whole through the VLA again (:meth:`Actor.act_many`'s ``skip``). Returns how many answers
    have no 3-D point for want of intrinsics."""
    queries = [q for _, q in rows]
    no_point = 0
    with partial.open("a", encoding="utf-8") as fh, \
            tqdm(total=len(rows), initial=start, desc="act", unit="query",
                 disable=not config.models.progress) as bar:
        answers = actor.act_many(queries, intrinsics=config.intrinsics, top_k=config.top_k,
                                 skip=start)
        for index, ((row, query), result) in enumerate(zip(rows[start:], answers, strict=True),
                                                      start=start + 1):
            files = {}
            if config.overlays:
                overlay = folder / "overlays" / f"{row:05d}.png"
                files["overlay"] = str(write_rgb_png(overlay, actor.overlay(result,
                                                                            query.image)))
            try:
                line = json.dumps({**record(result, actor, row=row), "files": files},
                                  allow_nan=False)
            except ValueError as err:
                raise ValueError(f"row {row} ({query.image}): the answer holds a number that "
                                 f"is not finite ({err}); check the router's and the decoder's "
                                 "weights") from None
            no_point += result.point_note is not None
            fh.write(line + "\n")
            fh.flush()  # a killed run keeps every line it wrote
            if index % actor.batch_size == 0 or index == len(rows):
                os.fsync(fh.fileno())
            bar.update()
    return no_point


def decode_failures(rows: dict[int, Query], failures: list[RowFailure]) -> list[RowFailure]:
    """``failures`` and the rows whose image or depth does not decode or fit
    (:func:`act.inputs.query_file_errors`), in row order."""
    failed = {f.row for f in failures}
    decoded = query_file_errors({r: q for r, q in rows.items() if r not in failed})
    failures = [*failures, *(RowFailure(r, str(rows[r].image), e) for r, e in decoded.items())]
    return sorted(failures, key=lambda f: f.row)


def act_queries(config: ActConfig, queries_file: str | os.PathLike[str],
                out: str | os.PathLike[str]) -> QueriesOutcome:
    """``affprobe act --queries FILE.csv --out DIR``: answer every readable row to
    ``answers.jsonl``; the rows that cannot be answered go to ``failures.csv``."""

    config.validate()
    rows, failures = read_query_rows(queries_file)
    router, _ = check_parts(config)
    failures = decode_failures(rows, failures)
    failed = {f.row for f in failures}
    good = [(r, q) for r, q in sorted(rows.items()) if r not in failed]
    total = len(good) + len(failures)
    if failures:
        print(f"affprobe act: warning: {len(failures)} of {total} rows cannot be answered "
              f"(row {failures[0].row}: {failures[0].error}); the others are, and "
              f"{Path(out) / FAILURES} lists every failed row", file=sys.stderr)
    inputs = input_record(config, queries_file, list(rows.values()), router)
    answered = [r for r, _ in good]
    check_folder_use(Path(out), queries=True)  # the other mode's folder: said as such
    with output_folder(out, AFFPROBE_ACT, resume=True) as folder:
        check_folder_use(folder, queries=True)
        partial = folder / PARTIAL
        check_resume(partial, read_run_record(folder), inputs, answered)
        # the models load before anything in the folder is cut or rewritten
        actor = load_actor(config) if good else None
        mark_folder(folder, AFFPROBE_ACT, config, queries=str(queries_file), rows=total,
                    failed=[f.row for f in failures], inputs=inputs,
                    models=actor.models if actor is not None else None)
        start = resume_point(partial, answered)
        no_point = _answer_rows(actor, config, good, start, partial, folder) if good else 0
        partial.touch()
        fsync_path(partial)
        failures_file = folder / FAILURES
        if failures:
            write_failures(failures_file, failures)
        elif failures_file.exists():
            failures_file.unlink()  # a previous run's: every row is answered now
        answers = commit(partial, folder / ANSWERS)
    return QueriesOutcome(answers, total, failures, failures_file if failures else None,
                          no_point)
