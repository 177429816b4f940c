"""Write a file so that readers see the old content or the new, never half of either.

A failure to write (a read-only folder, a full disk, a file-size limit) is one `HostError`
naming the path, and leaves the path as it was.
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from host.errors import HostError


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "w") -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success fsync and rename it over ``path``.

    On any exception the temporary file is removed and ``path`` is left as it was.
    """
    target = Path(path)
    refuse_special(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=target.parent or ".", prefix=f".{target.name}.",
                                   suffix=".tmp")
    except OSError as exc:
        raise write_error(path, exc) from exc
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600: give the user's usual mode
        with os.fdopen(fd, mode, newline="" if "b" not in mode else None) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise write_error(path, exc) from exc
        raise


def _umask() -> int:
    mask = os.umask(0)  # the only way to read it is to set it
    os.umask(mask)
    return mask


def refuse_special(path: str | os.PathLike[str]) -> None:
    """HostError unless ``path`` is absent or a regular file: a new file would be renamed over
    it, and as root that replaces a device such as /dev/null with a plain file."""
    if os.path.exists(path) and not os.path.isfile(path):
        raise HostError(f"cannot write {os.fspath(path)}: not a regular file (a device, FIFO "
                        "or folder): name a file")


def write_error(path: str | os.PathLike[str], exc: OSError, what: str = "") -> HostError:
    """``cannot write [WHAT ]PATH: why`` (a full disk and a file-size limit both say so)."""
    why = exc.strerror or str(exc)
    if exc.errno in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT):
        why += " (disk full or file size limit)"
    return HostError(f"cannot write {what + ' ' if what else ''}{os.fspath(path)}: {why}")


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    with atomic_open(path, "w") as f:
        f.write(text)
