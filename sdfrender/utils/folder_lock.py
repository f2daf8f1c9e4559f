"""One writer per output folder: a second sdfrender process that would write there is refused.

A command that writes a folder holds an exclusive ``flock`` on
``<folder>/.sdfrender.lock`` while it runs. The kernel releases it when the
process ends, however it ends (kill -9 and the OOM killer included), so a
crashed run never leaves a folder locked; the file stays behind, holding the
last writer's command and pid for the message. Readers take no lock.
The shards of one command (``--shard``, the ranks of a torchrun) write one
folder together: each holds a shared lock, which excludes an exclusive writer
(a whole run, a merge) but not the other shards.
POSIX only (``fcntl``), as sdfrender is.
"""

from __future__ import annotations

import errno
import fcntl
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

LOCK_NAME = ".sdfrender.lock"


class FolderBusy(RuntimeError):
    """Another process is writing the folder."""


class FolderNotWritable(RuntimeError):
    """The output folder cannot be created or written."""


def exclusive_folder(folder: Path, command: str):
    """Create ``folder`` if needed and hold its lock for the ``with`` block; yield the folder."""
    return _locked_folder(folder, command, fcntl.LOCK_EX)


def shared_folder(folder: Path, command: str):
    """As :func:`exclusive_folder`, but other shared holders (the other shards) may hold it too."""
    return _locked_folder(folder, command, fcntl.LOCK_SH)


@contextmanager
def _locked_folder(folder: Path, command: str, mode: int) -> Iterator[Path]:
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        handle = os.open(folder / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    except FileExistsError:
        raise FolderNotWritable(f"{folder}: not a folder (a file is in the way)") from None
    except OSError as error:
        raise FolderNotWritable(f"{folder}: cannot write here ({error.strerror or error})") from None
    try:
        try:
            fcntl.flock(handle, mode | fcntl.LOCK_NB)
        except OSError as error:
            if error.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            holder = os.pread(handle, 200, 0).decode(errors="replace").strip() or "process"
            raise FolderBusy(f"{folder}: another sdfrender {holder} is writing here; wait until it ends, or "
                             "use another folder") from None
        os.ftruncate(handle, 0)
        os.pwrite(handle, f"{command} (pid {os.getpid()})\n".encode(), 0)
        yield folder
    finally:
        os.close(handle)  # releases the lock
