"""Files the user names on the command line, read only if they are regular files of a sane
size: a FIFO would block the reader until a writer came, and a device such as /dev/zero
never ends. So reading opens without blocking and checks what it opened.
"""
from __future__ import annotations

import os
import stat
import tomllib
from pathlib import Path
from typing import Any, BinaryIO

TOML_LIMIT_BYTES = 1 << 20  # a config or campaign spec is a few kB; this is generous


class FileError(ValueError):
    """The file cannot be read or written as asked; the message is one line for the user."""


def open_regular(path: Path) -> BinaryIO:
    """``path`` opened for reading if it is a regular file: never a FIFO that would wait for
    a writer, nor a device that never ends. FileError otherwise."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as error:
        raise FileError(f"cannot read {path}: {error.strerror or error}") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        kinds = {stat.S_ISDIR: "a directory", stat.S_ISFIFO: "a FIFO", stat.S_ISCHR: "a device"}
        kind = next((k for test, k in kinds.items() if test(mode)), "not a file")
        raise FileError(f"cannot read {path}: {kind}, not a regular file")
    os.set_blocking(fd, True)
    return os.fdopen(fd, "rb")


def read_toml(path: Path, limit_bytes: int = TOML_LIMIT_BYTES) -> dict[str, Any]:
    """The TOML document at ``path``: a regular file of at most ``limit_bytes``, UTF-8, and
    nested no deeper than the parser's recursion can go. FileError otherwise."""
    try:
        with open_regular(path) as fh:
            data = fh.read(limit_bytes + 1)
    except OSError as error:
        raise FileError(f"cannot read {path}: {error.strerror or error}") from None
    if len(data) > limit_bytes:
        raise FileError(
            f"cannot read {path}: larger than {limit_bytes / 2**20:g} MiB "
            "(a TOML file here is a few kB)"
        )
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise FileError(f"{path}: not UTF-8 text (byte {error.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise FileError(f"{path}: not valid TOML ({error})") from None
    except RecursionError:
        raise FileError(f"{path}: not valid TOML (arrays or tables nested too deeply)") from None
