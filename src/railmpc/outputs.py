"""Where results go: an output folder is checked before any work starts, and no command
deletes or overwrites what it did not write.

Every output folder holds a manifest, :data:`MANIFEST`, naming each file railmpc put there
and the command that wrote it. Before a command computes anything, :func:`check_output_place`
refuses (an :class:`OutputError`, one line):

- a path that is, or runs through, an existing file;
- a place it cannot write in (a read-only file system, ``/proc``, no permission), found by
  making and removing a probe folder where the command will write;
- a file it would write over that railmpc did not write there (not in the manifest);
- for a command that replaces its folder whole (``railmpc reproduce thesis``), a non-empty
  folder that is not a previous output of that command;

unless the user passes ``force`` (the last two only: a file is never turned into a folder).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

MANIFEST = ".railmpc-output.json"


class OutputError(ValueError):
    """An output place that cannot or must not be written."""


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _probe(folder: Path, what: str) -> None:
    """Make and remove a probe folder in ``folder``: the proof it can be written in."""
    try:
        probe = tempfile.mkdtemp(prefix=".railmpc-probe-", dir=folder)
    except OSError as err:
        raise OutputError(f"{what}: cannot write in {folder} ({err.strerror or err})") from None
    os.rmdir(probe)


def read_manifest(out_dir: Path) -> dict[str, str]:
    """The files railmpc wrote in ``out_dir``, each with the command that wrote it."""
    try:
        data = json.loads((out_dir / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    files = data.get("files") if isinstance(data, dict) else None
    return {str(k): str(v) for k, v in files.items()} if isinstance(files, dict) else {}


def record_outputs(out_dir: Path, command: str, names: Iterable[str]) -> None:
    """Add ``names`` (files or folders directly in ``out_dir``), written by ``command``, to
    the manifest (written under a temporary name and renamed)."""
    files = read_manifest(out_dir)
    files.update({n: command for n in names})
    text = json.dumps({"written_by": "railmpc", "files": dict(sorted(files.items()))}, indent=2) + "\n"
    fd, tmp = tempfile.mkstemp(prefix=f".{MANIFEST}.", dir=out_dir)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(text)
    os.replace(tmp, out_dir / MANIFEST)


def is_output_of(out_dir: Path, command: str) -> bool:
    """``out_dir`` holds nothing but what ``command`` wrote there."""
    files = read_manifest(out_dir)
    entries = [p.name for p in out_dir.iterdir() if p.name != MANIFEST]
    return bool(files) and all(files.get(n) == command for n in entries)


def check_output_place(
    out_dir: str | Path,
    writes: Iterable[str] = (),
    force: bool = False,
    replaces_folder_of: str | None = None,
    option: str = "--out",
) -> None:
    """Refuse ``out_dir`` before any work if it cannot or must not be written (see the
    module's text). ``writes``: the names the command puts in it; ``replaces_folder_of``:
    the command, if it replaces the folder whole."""
    out = Path(out_dir)
    base = _nearest_existing(out)
    if not base.is_dir():
        what = "is a file" if base == out else f"runs through the file {base}"
        raise OutputError(f"{option} {out}: {what}, not a folder")
    # staging folders are made beside the output folder, the result inside it
    where = f"{option} {out}"
    _probe(base if base != out else out.parent, where)
    if base == out:
        _probe(out, where)
    if not out.is_dir() or force:
        return
    if replaces_folder_of is not None:
        if any(out.iterdir()) and not is_output_of(out, replaces_folder_of):
            raise OutputError(
                f"{option} {out}: the folder holds files that are not an earlier output of railmpc "
                f"{replaces_folder_of}, which replaces its folder whole; choose another folder or pass --force"
            )
        return
    ours = read_manifest(out)
    clash = sorted(n for n in writes if (out / n).exists() and n not in ours)
    if clash:
        raise OutputError(
            f"{option} {out}: {', '.join(clash)} {'is' if len(clash) == 1 else 'are'} there and not written by "
            "railmpc; choose another folder or pass --force to replace"
            f" {'it' if len(clash) == 1 else 'them'}"
        )


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` under a temporary name, renamed when complete."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(text)
    os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp makes it private; a result is an ordinary file
    os.replace(tmp, path)


def current_umask() -> int:
    """The process's file-creation mask (read by setting it and setting it back)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def staged(out_dir: str | Path, command: str = "run") -> Iterator[tuple[Path, list[Path]]]:
    """A private folder beside ``out_dir`` to write a result into, and the list to name the
    files in: when the block ends, every file is moved into ``out_dir`` in one quick pass
    (each by an atomic rename, ``metrics.json`` last), so the slow work (figures) never
    leaves a half-replaced result behind; if the block raises, nothing is moved. Other
    files already in ``out_dir`` are left alone; the moved ones are recorded in its manifest
    as written by ``command`` (:mod:`railmpc.outputs`)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    names: list[Path] = []
    try:
        yield work, names
        for path in sorted(names, key=lambda p: p.name == "metrics.json"):
            os.chmod(path, 0o666 & ~current_umask())
            os.replace(path, out / path.name)
        record_outputs(out, command, [p.name for p in names])
    finally:
        shutil.rmtree(work, ignore_errors=True)
