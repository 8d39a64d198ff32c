"""Files the tool writes, kept safe: output paths checked before any work, and a manifest
in each output folder of the files the tool itself wrote there.

A folder's manifest (`MANIFEST_NAME`, JSON) lists, by name relative to the folder, every
file the tool wrote into it. A name is recorded *before* its file is written, so a run
killed in between leaves a recorded name, never an unrecorded file of ours. Only recorded
files are ever replaced without `--force` or removed (`--no-resume`, a stale best.toml):
a file the tool did not write is refused by name. Nothing here imports JAX.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable

from diffcapture.errors import ScenarioError

MANIFEST_NAME = ".diffcapture-written.json"


class OutputPathError(ScenarioError):
    """An output path that cannot be written, or a file there the tool did not write."""


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_output_file(path: str | Path, what: str = "output file", *,
                      force: bool = False) -> Path:
    """A file the command will write: its folder exists, the path is no folder, and no
    file is there already unless `force` (a file named on the command line may hold the
    user's own edits, and it has no folder manifest to say who wrote it)."""
    path = Path(path)
    if path.is_dir():
        raise OutputPathError(f"{what} {path}: is a folder, expected a file name")
    if path.exists() and not force:
        raise OutputPathError(f"{what} {path}: exists and would be overwritten; move it "
                              "away or pass --force")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        existing = _nearest_existing(parent)
        if existing.is_file():
            raise OutputPathError(f"{what} {path}: {existing} is a file, not a folder")
        raise OutputPathError(f"{what} {path}: folder {parent} does not exist")
    if not parent.is_dir():
        raise OutputPathError(f"{what} {path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK):
        raise OutputPathError(f"{what} {path}: folder {parent} is not writable")
    return path


def check_output_folder(folder: str | Path, names: Iterable[str] = (), *,
                        force: bool = False, what: str = "--out") -> Path:
    """An output folder the command will create or fill: not a file, under folders that
    are folders, writable; and none of `names` (files the command will write there) is a
    file the tool did not write, unless `force`."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise OutputPathError(f"{what} {folder}: is a file, expected a folder")
    existing = _nearest_existing(folder)
    if not existing.is_dir():
        raise OutputPathError(f"{what} {folder}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK):
        raise OutputPathError(f"{what} {folder}: {existing} is not writable")
    if folder.is_dir() and not force:
        ours = written_files(folder)
        for name in names:
            p = folder / name
            if p.is_dir():
                raise OutputPathError(f"{what} {folder}: {p} is a folder where the tool "
                                      "writes a file; move it away")
            if p.exists() and name not in ours:
                raise OutputPathError(f"{p}: a file this tool did not write would be "
                                      "overwritten; move it away or pass --force")
    return folder


def written_files(folder: str | Path) -> set[str]:
    """The names the folder's manifest lists (empty when it has none or it is damaged)."""
    try:
        data = json.loads((Path(folder) / MANIFEST_NAME).read_text("utf-8"))
        return {str(n) for n in data.get("files", [])}
    except (OSError, ValueError, AttributeError, TypeError):
        return set()


def record_written(path: str | Path) -> None:
    """Adds `path` to its folder's manifest (atomically; creates the folder)."""
    path = Path(path)
    folder = path.parent
    folder.mkdir(parents=True, exist_ok=True)
    names = written_files(folder)
    if path.name in names:
        return
    names.add(path.name)
    tmp = folder / f".{MANIFEST_NAME}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps({"written_by": "diffcapture", "files": sorted(names)},
                              indent=1), "utf-8")
    os.replace(tmp, folder / MANIFEST_NAME)


def remove_written(path: str | Path) -> bool:
    """Removes `path` if the tool wrote it (it is in its folder's manifest)."""
    path = Path(path)
    if path.name in written_files(path.parent) and path.is_file():
        path.unlink()
        return True
    return False


def remove_written_tree(folder: str | Path) -> list[Path]:
    """Removes every file the tool wrote under `folder` (each subfolder's manifest) and
    the folders left empty; returns the files it kept because the tool did not write
    them."""
    folder = Path(folder)
    kept: list[Path] = []
    if not folder.is_dir():
        return kept
    for sub in sorted((p for p in folder.rglob("*") if p.is_dir()), reverse=True) + [folder]:
        ours = written_files(sub)
        for p in sorted(sub.iterdir()):
            if p.is_file() and p.name != MANIFEST_NAME:
                if p.name in ours or (ours and p.name.startswith(".") and ".tmp" in p.name):
                    p.unlink()
                else:
                    kept.append(p)
        manifest = sub / MANIFEST_NAME
        if manifest.exists() and not any(p.name != MANIFEST_NAME for p in sub.iterdir()):
            manifest.unlink()
        if not any(sub.iterdir()):
            sub.rmdir()
    return kept


def write_text_file(path: str | Path, text: str, *, record: bool = True) -> None:
    """Atomic text file (written beside its name, then renamed over it), recorded in its
    folder's manifest unless `record` is False (a single file the user named)."""
    path = Path(path)
    if record:
        record_written(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, "utf-8")
    os.replace(tmp, path)
