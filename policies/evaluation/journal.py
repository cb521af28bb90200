"""An evaluation's journal: every finished task's episodes, appended as they finish.

``tacgraph evaluate`` writes its results when the whole run is done; a run that is killed
before then would lose every episode. The journal is a JSON-lines file beside the outputs:
its first line is the run's config, then one line per finished task (a grasp of one
policy, at one budget or, for a reference, at all), flushed and synced as it is written.
``--resume`` reads it back, skips the tasks it holds and appends the rest, so an
interrupted run completes with nothing lost and nothing run twice; a last line cut short by
the kill is dropped (its task runs again). Once the run's outputs are written, the journal
is deleted. Only JSON is read back: nothing in the file is executed.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import IO, Any

from policies.evaluation.results import EpisodeResult, _jsonable

__all__ = ["Journal", "journal_path"]

_FORMAT = "tacgraph-evaluation-journal/1"


def _holds_tasks(path: Path) -> bool:
    """Whether the journal has a line past its header (even one cut short)."""
    with open(path, "rb") as file:
        file.readline()
        return bool(file.read(1))


def journal_path(output: str | os.PathLike) -> Path:
    """Where the journal of a run writing ``output`` lives: ``<output>.partial.jsonl``."""
    output = Path(output)
    return output.with_name(output.name + ".partial.jsonl")


class Journal:
    """The journal of one run (see the module docstring).

    Args:
        path: The journal file.
        config: The run's config, as :func:`dataclasses.asdict` JSON: a journal of another
            config is refused.
        resume: Read an existing journal and go on; without it an existing journal is
            refused (it holds an interrupted run's episodes).

    Raises:
        FileExistsError: For an existing journal without ``resume``.
        ValueError: For a journal of another config, or one that is not a journal.
    """

    def __init__(self, path: str | os.PathLike, config: Any, resume: bool):
        self.path = Path(path)
        # The worker count does not change the results: a run may resume with another.
        self._config = _jsonable(dataclasses.asdict(config))
        self._config.pop("workers", None)
        self.done: dict[str, list[EpisodeResult]] = {}
        valid_bytes = 0
        if self.path.exists() and self.path.stat().st_size:
            self._check_is_journal()
        if self.path.exists() and _holds_tasks(self.path):
            if not resume:
                raise FileExistsError(
                    f"{self.path} holds an interrupted run's episodes: add --resume to "
                    "complete that run, or delete the file to start afresh"
                )
            valid_bytes = self._read()
        # No finished task (a run that stopped before its first grasp): nothing to keep.
        self._file: IO[str] = open(self.path, "a+", encoding="utf-8")
        self._file.truncate(valid_bytes)  # drop a line cut short by a kill
        if valid_bytes == 0:
            self._write({"format": _FORMAT, "config": self._config})

    def _check_is_journal(self) -> None:
        with open(self.path, "rb") as file:
            first = file.readline()
        try:
            record = json.loads(first)
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise ValueError(
                f"{self.path} is not an evaluation journal ({error}); move it out of the way"
            ) from error
        if not isinstance(record, dict) or record.get("format") != _FORMAT:
            raise ValueError(f"{self.path} is not an evaluation journal; move it out of the way")

    def _read(self) -> int:
        """Loads the finished tasks; returns the length of the journal's whole lines."""
        raw = self.path.read_bytes()
        lines = raw.split(b"\n")
        valid = 0
        for index, line in enumerate(lines[:-1]):  # the last piece has no newline: cut short
            try:
                record = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError) as error:
                what = (
                    "is not an evaluation journal" if index == 0 else f"line {index + 1} is damaged"
                )
                raise ValueError(f"{self.path} {what} ({error}); move it out of the way") from error
            if index == 0:
                self._check_header(record)
            else:
                try:
                    episodes = [EpisodeResult.from_json(e) for e in record["episodes"]]
                    self.done[record["task"]] = episodes
                except (KeyError, TypeError, ValueError) as error:
                    raise ValueError(
                        f"{self.path} line {index + 1} is not a task record ({error}); move "
                        "the file out of the way"
                    ) from error
            valid += len(line) + 1
        return valid

    def _check_header(self, record: Any) -> None:
        if not isinstance(record, dict) or record.get("format") != _FORMAT:
            raise ValueError(f"{self.path} is not an evaluation journal; move it out of the way")
        theirs = record.get("config", {})
        differ = sorted(
            key for key in set(theirs) | set(self._config)
            if theirs.get(key) != self._config.get(key)
        )  # fmt: skip
        if differ:
            details = "; ".join(
                f"{key}: journal {theirs.get(key)!r}, now {self._config.get(key)!r}"
                for key in differ
            )
            raise ValueError(
                f"{self.path} is the journal of another run ({details}); resume with the same "
                "flags, or delete it to start afresh"
            )

    def record(self, task: str, episodes: list[EpisodeResult]) -> None:
        """Appends one finished task's episodes, synced to disk before it returns."""
        self._write({"task": task, "episodes": [episode.to_json() for episode in episodes]})
        self.done[task] = list(episodes)

    def _write(self, record: dict[str, Any]) -> None:
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self, delete: bool = False) -> None:
        """Closes the file; ``delete`` removes it (the run's outputs are written)."""
        self._file.close()
        if delete:
            self.path.unlink(missing_ok=True)
