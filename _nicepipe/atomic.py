"""Write, then rename: an output that exists is whole.

Every stage writes its files through these helpers, so bad input or an interrupted run never
leaves a half-written output behind.
"""

from __future__ import annotations

import contextlib
import glob
import os
import shutil
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path

from nicepipe.errors import NicepipeError


@contextlib.contextmanager
def atomic_path(final: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``final``; on success rename it to ``final``, else delete it.

    The temporary name starts with '.' and ends with '.partial' so that globbing for outputs
    (e.g. ``*.h5``) never sees it. It carries the host and process id, so that a later write of
    the same output can remove what a killed writer (SIGKILL, power loss) left behind: see
    :func:`remove_stale_partials`.
    """
    final = Path(final)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise NicepipeError(f"cannot create folder {final.parent}: {exc.strerror or exc}") from exc
    if not os.access(final.parent, os.W_OK):
        raise NicepipeError(f"folder {final.parent} is not writable")
    fd, tmp_name = tempfile.mkstemp(prefix=f".{final.name}.{_owner()}.", suffix=".partial", dir=final.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_name, 0o666 & ~umask)  # mkstemp makes 0600; outputs should be as readable as any file
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.replace(tmp, final)
        remove_stale_partials(final)
    except BaseException:
        with contextlib.suppress(OSError):
            if tmp.is_dir():
                shutil.rmtree(tmp)
            else:
                tmp.unlink()
        raise


def _host() -> str:
    return socket.gethostname().replace(".", "_")  # the name's fields are separated by dots


def _owner() -> str:
    return f"{_host()}-{os.getpid()}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def remove_stale_partials(final: Path) -> list[Path]:
    """Delete the temporary files of ``final`` whose writer, a process on this host, is gone;
    files of live writers and of other hosts are left alone. Returns what was removed."""
    host = _host()
    removed = []
    for tmp in Path(final).parent.glob(f".{glob.escape(Path(final).name)}.*.partial"):
        owner = tmp.name[len(Path(final).name) + 2 :].split(".", 1)[0]
        name, _, pid = owner.rpartition("-")
        if name != host or not pid.isdigit() or _alive(int(pid)):
            continue
        with contextlib.suppress(OSError):
            shutil.rmtree(tmp) if tmp.is_dir() else tmp.unlink()
            removed.append(tmp)
    return removed


def write_text_atomic(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
