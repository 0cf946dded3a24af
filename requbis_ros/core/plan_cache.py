"""Plans kept on disk between runs (no ROS): the legged gaits' model checks take seconds
each (tens of seconds on a busy machine), and their results depend on nothing but the
core's code and the arguments, so a run keeps what it planned and the next one reads it.

A plan is filed under a digest of its name, its arguments and every source file of this
package (:func:`code_digest`): a changed core is a new key, never a stale plan. Files are
pickles of (key, plan), written whole or not at all (a temporary file renamed), read
only from a directory that the user owns and nobody else can write (a pickle runs code
when read); a file that does not read, or holds anything else, is planned again and
replaced.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pathlib
import pickle
import tempfile
from typing import Callable


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """sha256 over this package's source files (names and contents)."""
    h = hashlib.sha256()
    for path in sorted(pathlib.Path(__file__).resolve().parent.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def unsafe(directory: pathlib.Path) -> str:
    """Why plans must not be read from ``directory`` ('' when they may)."""
    st = directory.stat()
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        return f"{directory} belongs to another user"
    if st.st_mode & 0o022:
        return f"{directory} is writable by others"
    return ""


class PlanCache:
    """``get(name, args, compute)``: the plan of ``compute()`` from ``directory`` if a run
    kept it, else computed and kept. ``directory`` None: nothing kept (every call
    computes). :attr:`problem` says why a directory is not used (then nothing is kept)."""

    def __init__(self, directory: str | os.PathLike | None):
        self.directory = None if directory is None else pathlib.Path(directory)
        self.problem = ""
        self.hits = self.misses = 0
        if self.directory is not None:
            try:
                self.directory.mkdir(mode=0o700, parents=True, exist_ok=True)
                self.problem = unsafe(self.directory)
            except FileExistsError:
                self.problem = f"{self.directory} is not a directory"
            except OSError as e:
                self.problem = f"{self.directory}: {e.strerror}"
            if self.problem:
                self.directory = None

    @staticmethod
    def key(name: str, args: tuple) -> str:
        return hashlib.sha256(repr((name, args, code_digest())).encode()).hexdigest()

    def path(self, name: str, args: tuple) -> pathlib.Path | None:
        if self.directory is None:
            return None
        return self.directory / f"{name}-{self.key(name, args)[:20]}.pickle"

    def get(self, name: str, args: tuple, compute: Callable[[], object]):
        path = self.path(name, args)
        if path is not None:
            try:
                with open(path, "rb") as f:
                    kept = pickle.load(f)
                # (key, plan): a file that holds anything else is not ours
                if isinstance(kept, tuple) and len(kept) == 2 and \
                        kept[0] == self.key(name, args):
                    self.hits += 1
                    return kept[1]
            except FileNotFoundError:
                pass
            except Exception:  # noqa: BLE001 - a torn or foreign file: plan again
                pass
        self.misses += 1
        value = compute()
        if path is not None:
            self._keep(path, (self.key(name, args), value))
        return value

    def _keep(self, path: pathlib.Path, kept: tuple) -> None:
        try:
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".", suffix=".tmp")
            try:
                with os.fdopen(fd, "wb") as f:
                    pickle.dump(kept, f, protocol=pickle.HIGHEST_PROTOCOL)
                os.replace(tmp, path)
            except BaseException:
                os.unlink(tmp)
                raise
        except OSError:
            pass  # a full or read-only disk: the plan is used, not kept
