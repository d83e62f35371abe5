"""Files replaced whole: a reader, or a run killed during the write, finds the previous file or the
new one, never a part of one. Every file the package writes for later reading (config.json,
checkpoint.pt, curves.png, the synthetic-world and KITTI depth caches) goes through atomic_write."""
import os
import threading
from collections.abc import Callable
from typing import IO, Any

Content = bytes | str | Callable[[IO[bytes]], Any]


def temporary_path(path: str) -> str:
    """A hidden name beside ``path`` (the same file system, so os.replace is atomic), unique to this
    process and thread: writers of the same shared cache entry never write into each other's file."""
    folder, name = os.path.split(os.path.abspath(path))
    return os.path.join(folder, f".{name}.{os.getpid()}.{threading.get_ident()}.tmp")


def atomic_write(path: str, content: Content, durable: bool = False) -> None:
    """Writes ``path`` through a temporary file beside it, then os.replace.

    content: bytes, str (written as UTF-8), or a function that writes to the open temporary file
      (binary), e.g. ``lambda f: torch.save(state, f)`` or ``lambda f: np.savez_compressed(f, a=a)``.
    durable: fsync the data before the rename, so that a crash of the machine right after it cannot
      leave an empty file in place of the previous one (checkpoints).
    A failed write removes the temporary file and leaves ``path`` as it was."""
    tmp = temporary_path(path)
    try:
        with open(tmp, "wb") as f:
            if callable(content):
                content(f)
            else:
                f.write(content.encode("utf-8") if isinstance(content, str) else content)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
