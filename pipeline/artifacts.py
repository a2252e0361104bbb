"""The artifact store: one folder per stage, written atomically, reused when unchanged.

A stage folder holds its arrays, a ``stage.json`` (fingerprint of inputs and settings,
software version, wall time) and a debug picture. It is written under a temporary name and
renamed when complete, so an interrupted run never leaves a stage that a later run trusts.
"""
from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
import time
from pathlib import Path

VERSION = "0.1.0"


def fingerprint(*parts) -> str:
    """A stable hash of JSON-able parts (settings, upstream fingerprints, file stamps)."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


class StageFolder:
    """Context for writing one stage: ``with store.stage("segment", key, settings) as folder: ...``.

    ``folder / "name.npy"`` is a path in the stage's temporary folder; ``folder.summary``, a dict
    of key figures, goes into ``stage.json`` for ``elastomap inspect``.
    """

    def __init__(self, root: Path, name: str, key: str, settings: dict):
        self.root, self.name, self.key, self.settings = root, name, key, settings
        self.final = root / name
        self.tmp = root / f".{name}.partial"
        self.summary: dict = {}

    def __truediv__(self, name: str) -> Path:
        return self.tmp / name

    def __enter__(self) -> "StageFolder":
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        self.tmp.mkdir(parents=True)
        self.start = time.perf_counter()
        return self

    def __exit__(self, kind, value, tb):
        if kind is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            return False
        seconds = time.perf_counter() - self.start
        record = {"stage": self.name, "fingerprint": self.key, "settings": self.settings, "version": VERSION,
                  "seconds": seconds, "summary": self.summary}
        (self.tmp / "stage.json").write_text(json.dumps(record, indent=2, default=str))
        if self.final.exists():
            shutil.rmtree(self.final)
        self.tmp.rename(self.final)
        return False


def make_folder(path: str | Path, what: str) -> Path:
    """Create ``path`` (and its parents) and check that it can be written, or say in one line why not.

    ``what`` names the folder for the user ("output folder"). Raises ValueError, not OSError, so that
    the message says which folder and what is wrong with it (a file in the way, a read-only disk).
    """
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as error:
        blocker = next((p for p in (path, *path.parents) if p.exists() and not p.is_dir()), None)
        reason = f"{blocker} is a file, not a folder" if blocker else (error.strerror or str(error))
        raise ValueError(f"cannot write the {what} {path}: {reason}") from None
    return path


class ArtifactStore:
    def __init__(self, root: str | Path):
        self.root = make_folder(root, "output folder")

    def is_current(self, name: str, key: str) -> bool:
        record = self.root / name / "stage.json"
        return record.exists() and json.loads(record.read_text()).get("fingerprint") == key

    def stage(self, name: str, key: str, settings: dict) -> StageFolder:
        return StageFolder(self.root, name, key, settings)

    def seconds(self, name: str) -> float:
        return json.loads((self.root / name / "stage.json").read_text())["seconds"]
