"""Files the user names on the command line: read only if they are regular files of a sane
size, and written through a new file beside the target, renamed into place.

A FIFO would block the reader until a writer came, and a device such as /dev/zero never ends;
a symlink planted at a predictable temporary name would redirect a write to its target. So
reading opens without blocking and checks what it opened, and a temporary file is created
exclusively (``O_EXCL``, which never follows a link) under a random name, then renamed.
"""

from __future__ import annotations

import errno
import os
import secrets
import stat
import tomllib
from pathlib import Path
from typing import Any, BinaryIO

from twip_hil.errors import UsageError

TOML_LIMIT_BYTES = 1 << 20  # a config or campaign spec is a few kB; this is generous
NEW_FILE_ATTEMPTS = 100
_NO_HARD_LINKS = {errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EXDEV, errno.EMLINK}


class FileError(UsageError):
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


class NewFile:
    """A new, empty file beside ``target``, ``NAME.<random>.partial``, created exclusively
    (an existing file or a symlink at that name is never opened), mode as the umask allows;
    written through ``file``, then ``publish``-ed onto ``target``. Leaving the ``with`` block
    unpublished removes it. OSError if it cannot be created."""

    def __init__(self, target: Path) -> None:
        self.target = target
        flags = os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
        for _ in range(NEW_FILE_ATTEMPTS):
            self.path = target.with_name(f"{target.name}.{secrets.token_hex(4)}.partial")
            try:
                fd = os.open(self.path, flags, 0o666)
            except FileExistsError:
                continue
            self.file: BinaryIO = os.fdopen(fd, "w+b")
            return
        raise FileExistsError(errno.EEXIST, "no free temporary name", str(target))

    def __enter__(self) -> NewFile:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.discard()

    def publish(self, *, overwrite: bool) -> None:
        """Move the file, its data on disk first, onto ``target``. Without ``overwrite``,
        FileExistsError if anything (a file, a symlink) is at ``target``: the hard link that
        makes the name fails rather than replace it. OSError if the move fails; the
        temporary name is gone either way."""
        try:
            self.file.flush()
            os.fsync(self.file.fileno())
            self.file.close()
            if overwrite:
                os.replace(self.path, self.target)
                return
            try:
                os.link(self.path, self.target, follow_symlinks=False)
            except OSError as error:
                if error.errno not in _NO_HARD_LINKS:  # EEXIST is not among them
                    raise
                if os.path.lexists(self.target):  # a file system without hard links (FAT)
                    raise FileExistsError(
                        errno.EEXIST, os.strerror(errno.EEXIST), str(self.target)
                    ) from None
                os.replace(self.path, self.target)
        finally:
            self.discard()

    def discard(self) -> None:
        """Close and remove the temporary file (nothing if it was published)."""
        self.file.close()
        self.path.unlink(missing_ok=True)
