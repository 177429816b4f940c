"""Read an input file whole: a regular file only, and never more than a cap.

Every reader of a user's file (run log, model.json, gains.json) goes through `read_bytes`, so
a symlink to /dev/zero cannot read without bound, a FIFO cannot block, a folder or a serial
port is named as what it is, and a file too large for its kind is refused before it is read.
Each failure is one `HostError`: ``cannot read <what> <path>: <why>``.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat

from host.errors import HostError

MiB = 1 << 20
_CHUNK = 1 * MiB
JSON_MAX_BYTES = 16 * MiB  # model.json and gains.json are a few KiB

# what stat's file type is, in words (S_ISREG is the only one read)
_KINDS = ((stat.S_ISDIR, "a folder"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
          (stat.S_ISSOCK, "a socket"))


def read_bytes(path: str | os.PathLike[str], what: str, max_bytes: int) -> bytes:
    """The contents of the regular file ``path`` (symlinks followed), at most ``max_bytes``.

    ``what`` names the file's kind in the error ("run log", "model", "gains file").  The file
    type is checked before opening (opening a tty or FIFO has effects of its own) and again on
    the descriptor (the path may change in between); the open is non-blocking, so a FIFO put
    there in between cannot block either.
    """
    try:
        _check(path, what, os.stat(path), max_bytes)
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except OSError as exc:
        raise _error(path, what, exc.strerror or str(exc)) from None
    try:
        _check(path, what, os.fstat(fd), max_bytes)
        chunks, size = [], 0
        while size <= max_bytes:  # the file may grow after fstat: read one byte past the cap
            chunk = os.read(fd, min(_CHUNK, max_bytes + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as exc:
        raise _error(path, what, exc.strerror or str(exc)) from None
    finally:
        os.close(fd)
    if size > max_bytes:
        raise _error(path, what, _too_large(max_bytes))
    return b"".join(chunks)


def sha256_hex(path: str | os.PathLike[str]) -> str:
    """The SHA-256 of the file's bytes as hex: what a model or gains file records of the file it
    was made from (run log, model.json).  Read in chunks, the file closed whatever happens."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(_CHUNK), b""):
            digest.update(chunk)
    return digest.hexdigest()


def loads_json(text: str | bytes, parse_constant=None):
    """``json.loads``, with nesting too deep for the parser as a ValueError (not a
    RecursionError that escapes every ``except ValueError``)."""
    try:
        return json.loads(text, parse_constant=parse_constant)
    except RecursionError:
        raise ValueError("nested too deeply to parse") from None


def _check(path, what: str, st: os.stat_result, max_bytes: int) -> None:
    if not stat.S_ISREG(st.st_mode):
        kind = next((name for test, name in _KINDS if test(st.st_mode)), "not a regular file")
        raise _error(path, what, f"is {kind}, not a regular file")
    if st.st_size > max_bytes:
        raise _error(path, what, _too_large(max_bytes))


def _too_large(max_bytes: int) -> str:
    return f"larger than {_size(max_bytes)}, more than this kind of file holds"


def _size(n: int) -> str:
    return f"{n // MiB} MiB" if n >= MiB and n % MiB == 0 else f"{n} bytes"


def _error(path, what: str, why: str) -> HostError:
    return HostError(f"cannot read {what} {os.fspath(path)}: {why}")
