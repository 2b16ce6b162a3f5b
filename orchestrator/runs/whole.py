"""A file written whole or not at all: the bytes go to a temporary file of this writer's own
beside the target, renamed onto it once complete, removed on any failure. An interruption, a
full disk or a folder under the target's name leaves no half file under the name, and two
writers of one target each rename a whole file (the last one stays)."""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import BinaryIO, Iterator


@contextlib.contextmanager
def replaced_whole(path: Path, suffix: str = ".part") -> Iterator[BinaryIO]:
    """Context: a binary file to write ``path``'s bytes into. The temporary file is hidden (a
    leading dot), ends in ``suffix`` and gets mode 0644: mkstemp makes it private, a result is not."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)  # a folder under path's name refuses it (IsADirectoryError)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
