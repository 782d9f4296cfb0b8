"""Durable, non-destructive file writes for results that cannot be remade cheaply.

Calibrations (binaural, stereo, camera-IMU) come from a measuring session with the head; a
half-written file or a silently replaced one throws that session away. Every writer of such a
file goes through :func:`atomic_write_bytes`: the bytes go to a temporary file in the same
folder, are fsync'ed, and replace the target in one ``os.replace`` (a crash leaves the old file
or the new one, never a mixture), and an existing file is only replaced when the caller says so.
:func:`check_writable` runs the same checks before a measurement starts, so that a mistyped
``--out`` is refused before the session, not after it.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from impep.models.errors import ConfigError, DataError

__all__ = [
    "atomic_write_bytes",
    "check_creatable",
    "check_output_file",
    "check_output_folder",
    "check_writable",
]


def check_writable(path: str | Path, *, overwrite: bool = False) -> Path:
    """Refuse a target that cannot be written, or that exists when ``overwrite`` is False.

    Parameters
    ----------
    path : str or Path
        The file to be written. Missing parent folders are allowed (they are created).
    overwrite : bool
        Whether an existing file may be replaced.

    Returns
    -------
    Path

    Raises
    ------
    DataError
        If ``path`` is a folder, exists and ``overwrite`` is False, or lies under a file.

    Examples
    --------
    >>> import tempfile
    >>> folder = Path(tempfile.mkdtemp())
    >>> check_writable(folder / "cal.npz").name
    'cal.npz'
    >>> (folder / "cal.npz").write_bytes(b"measured")
    8
    >>> check_writable(folder / "cal.npz")
    Traceback (most recent call last):
    ...
    impep.models.errors.DataError: ... already exists; ...
    """
    path = Path(path)
    if path.is_dir():
        raise DataError("is a folder, not a file to write", path=str(path))
    if path.exists() and not overwrite:
        raise DataError("already exists; refusing to replace it (choose another name, or "
                        "ask for it to be overwritten, e.g. --force)", path=str(path))
    check_creatable(path)
    return path


def check_creatable(path: str | Path, *, what: str = "file", field: str = "") -> None:
    """Refuse a path whose nearest existing ancestor is not a writable folder.

    Parameters
    ----------
    path : str or Path
        A file or folder to be created (missing parent folders are allowed).
    what : str
        ``"file"`` or ``"folder"``, for the message.
    field : str
        The option that named it (``"--out"``), prefixed to the message when given.

    Raises
    ------
    DataError
        If that ancestor is a file (or a dangling link), or has no write permission.
    """
    path = Path(path)
    prefix = f"{field}: " if field else ""
    existing = next((p for p in path.parents if os.path.lexists(p)), Path("."))
    if not existing.is_dir():
        raise DataError(f"{prefix}cannot create the {what}: {existing} is a file, not a folder",
                        path=str(path))
    if not os.access(existing, os.W_OK | os.X_OK):
        raise DataError(f"{prefix}cannot create the {what}: no write permission in {existing}",
                        path=str(path))


def atomic_write_bytes(path: str | Path, data: bytes, *, overwrite: bool = False) -> Path:
    """Write ``data`` to ``path`` through a temporary file, fsync and ``os.replace``.

    Parameters
    ----------
    path : str or Path
        Target file; missing parent folders are created.
    data : bytes
        The whole content.
    overwrite : bool
        Whether an existing ``path`` may be replaced (else :class:`DataError`).

    Returns
    -------
    Path
        ``path``.

    Examples
    --------
    >>> import tempfile
    >>> target = Path(tempfile.mkdtemp()) / "sub" / "a.bin"
    >>> atomic_write_bytes(target, b"one").read_bytes()
    b'one'
    >>> atomic_write_bytes(target, b"two", overwrite=True).read_bytes()
    b'two'
    """
    path = check_writable(path, overwrite=overwrite)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        with open(temporary, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        if not overwrite and path.exists():  # appeared while writing: keep it
            temporary.unlink()
            raise DataError("already exists; refusing to replace it", path=str(path))
        os.replace(temporary, path)
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except DataError:
        raise
    except OSError as exc:
        raise DataError(f"cannot write the file ({exc.strerror or exc})", path=str(path)) from None
    return path


def check_output_folder(path: str | Path, *, field: str = "--out") -> Path:
    """Refuse, before any work is done, an output folder that cannot be written.

    Every command that computes for a while and then writes a folder (``impep report``,
    ``impep analyze``, ``impep bench``) calls this first, so that a mistyped ``--out`` is
    reported in one line before the work, not as an ``OSError`` after it. Nothing is
    created: a missing folder is allowed when its nearest existing ancestor is a writable
    folder (it is made when the results are written).

    Parameters
    ----------
    path : str or Path
        The output folder.
    field : str
        The option that named it, for the message.

    Returns
    -------
    Path

    Raises
    ------
    DataError
        If ``path`` is a file (or a dangling link), lies under a file, or is (or would be
        created in) a folder without write permission.

    Examples
    --------
    >>> import tempfile
    >>> root = Path(tempfile.mkdtemp())
    >>> check_output_folder(root / "new" / "report").name
    'report'
    >>> _ = (root / "notes.txt").write_text("x")
    >>> check_output_folder(root / "notes.txt" / "report")
    Traceback (most recent call last):
    ...
    impep.models.errors.DataError: ...: --out: cannot create the folder: ... is a file, not a folder
    """
    path = Path(path)
    if os.path.lexists(path):
        if not path.exists():
            raise DataError(f"{field} must be a folder, but this is a dangling link",
                            path=str(path))
        if not path.is_dir():
            raise DataError(f"{field} must be a folder, but this is a file", path=str(path))
        if not os.access(path, os.W_OK | os.X_OK):
            raise DataError(f"{field}: no write permission in this folder", path=str(path))
        return path
    check_creatable(path, what="folder", field=field)
    return path


def check_output_file(path: str | Path, *, field: str = "--out",
                      suffixes: Sequence[str] = ()) -> Path:
    """Refuse, before any work is done, an output file that cannot be written.

    An existing file may be replaced (previews and renderings can be made again).

    Parameters
    ----------
    path : str or Path
        The file to be written.
    field : str
        The option that named it, for the message.
    suffixes : sequence of str
        Allowed file name endings, lower case with the dot (``(".png",)``); empty: any.

    Returns
    -------
    Path

    Raises
    ------
    ConfigError
        If the name does not end in one of ``suffixes``.
    DataError
        If ``path`` is a folder, lies under a file, or its folder is not writable.

    Examples
    --------
    >>> check_output_file("frame.png", suffixes=(".png",)).name
    'frame.png'
    >>> check_output_file("frame.jpg", suffixes=(".png",))
    Traceback (most recent call last):
    ...
    impep.models.errors.ConfigError: --out must be a .png file, got frame.jpg
    """
    path = Path(path)
    if suffixes and path.suffix.lower() not in suffixes:
        raise ConfigError(f"{field} must be a {' or '.join(suffixes)} file, got {path}")
    if path.is_dir():
        raise DataError(f"{field} must be a file, but this is a folder", path=str(path))
    if os.path.lexists(path):
        if not path.exists():
            raise DataError(f"{field} is a dangling link", path=str(path))
        if not os.access(path, os.W_OK):
            raise DataError(f"{field}: no write permission for this file", path=str(path))
        return path
    check_creatable(path, what="file", field=field)
    return path


# ================================================================================ writer
