"""Writing reports so that none is left half-written, with the user's usual permissions.

Every report (``trajectory.csv`` and ``run.json``, a calibration, the fit's files, a
study's ``report.md``, the bench's table and plot) is written to a temporary file in
its folder and renamed into place once complete. Temporary files are private
(``mkstemp`` makes them 0600); the reports get the mode new files get under the user's
umask, so that lab-mates can read them.

:class:`AtomicWriter` writes several files that belong together: none is renamed
until all are written, and none is renamed if one of them cannot be (a folder in its
place), so a failed run leaves the previous reports as they were.
:func:`write_atomic` writes one file.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable

from .errors import InputError


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: The process's umask, read once at import (reading it means setting it, which is not
#: safe while other threads create files).
UMASK = _current_umask()


def usual_mode(path: str | os.PathLike, folder: bool = False) -> None:
    """Give ``path`` the mode a new file (or folder) gets under the user's umask."""
    os.chmod(path, (0o777 if folder else 0o666) & ~UMASK)


def make_folder(folder: str | os.PathLike, what: str = "the output folder") -> Path:
    """Create ``folder`` (and its parents); :class:`InputError` naming it if that fails
    (a file in its place, no permission)."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise InputError(f"{folder}: cannot create {what}: a file is in the way") from None
    except OSError as exc:
        raise InputError(f"{folder}: cannot create {what} ({exc.strerror or exc})") from None
    return folder


def _temporary(folder: Path, name: str) -> Path:
    suffix = Path(name).suffix
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{Path(name).stem}.", suffix=f".tmp{suffix}",
                                   dir=folder)
    except OSError as exc:
        raise InputError(f"{folder / name}: cannot write ({exc.strerror or exc})") from None
    os.close(fd)
    usual_mode(tmp)
    return Path(tmp)


def _check_target(final: Path) -> None:
    if final.is_dir():
        raise InputError(f"{final}: cannot write the report: a folder is in its place")


class AtomicWriter:
    """Write several output files so that none is left half-written.

    Every file is first written to a temporary file in the output folder;
    :meth:`commit` checks that each can take its place and then renames them all
    (``os.replace``). On error, :meth:`abort` removes the temporary files. Used as a
    context manager it commits on success and aborts on an exception.

    Parameters
    ----------
    out_dir : str or Path
        The output folder, created if missing (:class:`InputError` if it cannot be).
    """

    def __init__(self, out_dir: str | os.PathLike):
        self.out_dir = make_folder(out_dir)
        self._pending: list[tuple[Path, Path]] = []

    def path_for(self, name: str) -> Path:
        """A fresh temporary path in the output folder for the final file ``name``."""
        tmp = _temporary(self.out_dir, name)
        self._pending.append((tmp, self.out_dir / name))
        return tmp

    def write_text(self, name: str, text: str) -> None:
        """Write ``text`` (UTF-8) as the file ``name``."""
        self.path_for(name).write_text(text, encoding="utf-8")

    def commit(self) -> list[Path]:
        """Rename every written file into place; returns their final paths."""
        try:
            for _, final in self._pending:
                _check_target(final)
        except InputError:
            self.abort()
            raise
        done = []
        try:
            for tmp, final in self._pending:
                os.replace(tmp, final)
                done.append(final)
        except OSError as exc:
            self.abort()
            raise InputError(f"{self.out_dir}: cannot write the reports "
                             f"({exc.strerror or exc})") from None
        self._pending = []
        return done

    def abort(self) -> None:
        """Remove the temporary files not yet renamed."""
        for tmp, _ in self._pending:
            try:
                tmp.unlink()
            except FileNotFoundError:
                pass
        self._pending = []

    def __enter__(self) -> "AtomicWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


def write_atomic(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Write one file through a temporary one: ``write(tmp)`` fills it, then it is
    renamed to ``path`` (its folder created if missing).

    Parameters
    ----------
    path : str or Path
        The final file.
    write : callable
        Called with the temporary path; raise to abandon the file (the previous
        ``path``, if any, stays).

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    with AtomicWriter(path.parent if str(path.parent) else Path(".")) as writer:
        try:
            write(writer.path_for(path.name))
        except OSError as exc:
            raise InputError(f"{path}: cannot write ({exc.strerror or exc})") from None
    return path
