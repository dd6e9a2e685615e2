"""Where a log is written: ``NAME.mcap.active`` while it is written, renamed ``NAME.mcap``
once finished, so a file without the suffix is always complete.

The names are taken exclusively, so that two runs never write one file, and a finished or
unfinished log already there is never overwritten.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from twip_hil.record.logerrors import LogPathError

ACTIVE_SUFFIX = ".active"


def default_log_paths(directory: Path = Path("logs")) -> Iterator[Path]:
    """``logs/run-YYYYmmdd-HHMMSS.mcap``, then the same suffixed ``-2``, ``-3``...: the
    recorder takes the first it can create exclusively, so concurrent runs never collide."""
    stem = time.strftime("run-%Y%m%d-%H%M%S")
    yield directory / f"{stem}.mcap"
    for n in range(2, 10_000):
        yield directory / f"{stem}-{n}.mcap"


def active_path_for(path: Path) -> Path:
    return path.with_name(path.name + ACTIVE_SUFFIX)


def create_log_file(path: Path | None) -> tuple[Path, BinaryIO]:
    """Create ``path``'s ``.active`` file exclusively (None: the first free default name).

    Only the default directory (``logs``) is created, and only its last level: a ``--log``
    into a directory that is not there (a USB stick not mounted) must not write to the file
    system underneath. LogPathError, one line, for anything that stops it: no file name, a
    missing directory or a parent that is not one, no permission, a finished log or an
    unfinished one already there.
    """
    if path is not None and Path(path).name in ("", ".."):
        raise LogPathError("the log needs a file name, e.g. --log logs/run.mcap")
    candidates = default_log_paths() if path is None else iter([Path(path)])
    for candidate in candidates:
        if path is not None:
            _check_directory(candidate.parent)
        _make_directory(candidate.parent)
        active = active_path_for(candidate)
        try:
            exists = candidate.exists()
            file = None if exists else open(active, "xb")  # noqa: SIM115 - the recorder's
        except FileExistsError:
            if path is None:
                continue
            raise LogPathError(
                f"{active} exists: an unfinished log; "
                "salvage it with `twip-hil recover` or remove it"
            ) from None
        except OSError as exc:
            raise LogPathError(f"cannot create the log {active}: {exc.strerror or exc}") from None
        if file is not None:
            return candidate, file
        if path is not None:
            raise LogPathError(f"{candidate} exists: give another --log")
    raise LogPathError("no free default log name in logs/: give --log")


def _check_directory(directory: Path) -> None:
    """LogPathError if a directory asked for is not there."""
    try:
        os.stat(directory)
    except FileNotFoundError:
        raise LogPathError(
            f"cannot create the log: no directory {directory} (create it first)"
        ) from None
    except OSError:
        pass  # not a directory, no permission: creating the file says which


def _make_directory(directory: Path) -> None:
    """The directory's last level, if it is not there."""
    try:
        directory.mkdir(exist_ok=True)
    except FileExistsError:
        raise LogPathError(f"cannot create the log: {directory} is not a directory") from None
    except OSError as exc:
        raise LogPathError(
            f"cannot create the log directory {directory}: {exc.strerror or exc}"
        ) from None


def fsync_directory(directory: Path) -> None:
    """Make a rename durable; not every platform can open a directory."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
