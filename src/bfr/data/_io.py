"""Small file helpers shared by the writers: atomic writes with the umask's file mode, the
safetensors bytes of a module's weights, names that may become path components, and the check that
an output folder is this tool's own before a run writes into it."""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Iterable

#: A name that may become one path component: letters, digits, ``._+-``, not starting with a dot.
SAFE_NAME = re.compile(r"[A-Za-z0-9_+-][A-Za-z0-9._+-]*")


class OutputFolderError(ValueError):
    """An output folder holds files that this tool did not write (a run would overwrite them)."""


#: Folders this process has cleared of stale temporaries (each is scanned once per process).
_CLEANED: set[Path] = set()
#: The temporary name of :func:`atomic_write_bytes`: ``.<name>.<pid>.tmp``.
_TEMPORARY = re.compile(r"\..+\.(\d+)\.tmp")


def _remove_stale_temporaries(folder: Path) -> None:
    """Delete the ``.<name>.<pid>.tmp`` files in ``folder`` left by writers that no longer run (a
    killed process never reaches its cleanup); once per folder and process, as it lists the folder."""
    if folder in _CLEANED:
        return
    _CLEANED.add(folder)
    for entry in os.scandir(folder):
        match = _TEMPORARY.fullmatch(entry.name)
        pid = int(match.group(1)) if match else os.getpid()
        if pid != os.getpid() and entry.is_file() and not _process_alive(pid):
            Path(entry.path).unlink(missing_ok=True)


def _process_alive(pid: int) -> bool:
    """Whether a process ``pid`` runs on this machine (signal 0 checks without sending anything)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` via ``.<name>.<pid>.tmp`` in the same folder and ``os.replace``.

    The file gets the mode a plain ``open()`` would give it (the umask's), and temporaries of
    earlier writers that were killed are removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(path.parent)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)  # the umask applies, as for open()
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """``atomic_write_bytes`` for text, always UTF-8 with ``\\n`` line ends."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def state_dict_bytes(module: Any, metadata: dict[str, str] | None = None) -> bytes:
    """safetensors bytes of ``module.state_dict()`` (contiguous CPU copies), with ``metadata``."""
    from safetensors.torch import save

    return save({k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}, metadata=metadata)


def check_name(name: str, what: str) -> str:
    """Return ``name`` if it can safely be one path component (:data:`SAFE_NAME`: no ``/``, no
    leading dot, so no ``..``), else raise ``ValueError`` naming ``what`` it is."""
    if not isinstance(name, str) or not SAFE_NAME.fullmatch(name):
        raise ValueError(f"{what} {name!r} cannot be used as a file name: use letters, digits and ._+- "
                         "(not starting with a dot)")
    return name


def check_output_folder(root: str | os.PathLike, own: Iterable[str], what: str) -> Path:
    """Refuse to write into ``root`` unless it is missing, empty (but for this tool's temporaries), or
    holds one of the ``own`` marker files (relative paths of the manifest a run of this tool writes
    there first).

    Raises :class:`OutputFolderError` naming the folder and a few of its entries."""
    root = Path(root)
    if not root.exists():
        return root
    if not root.is_dir():
        raise OutputFolderError(f"{root}: {what} output must be a folder, this is a file")
    if any((root / marker).is_file() for marker in own):
        return root
    entries = sorted(p.name for p in root.iterdir() if not _TEMPORARY.fullmatch(p.name))  # a writer's own
    if entries:
        shown = ", ".join(entries[:5]) + (f", ... ({len(entries)} entries)" if len(entries) > 5 else "")
        raise OutputFolderError(
            f"{root}: not empty and not written by {what} (no {' or '.join(own)}; holds {shown}); "
            "choose a new or empty folder")
    return root
