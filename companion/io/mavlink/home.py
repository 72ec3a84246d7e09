"""A ``$HOME`` MAVSDK can live with.

MAVSDK 4.1's native library keeps a component-metadata cache under ``$HOME/.cache/mavsdk``
and looks at it with ``std::filesystem::status``, which throws when the path cannot be looked
at (permission denied: a system user's home behind systemd's ``ProtectHome=yes``, a home of
another user); nothing catches it, so the library calls ``std::terminate`` and the whole
service dies of SIGABRT before it has monitored anything (issue 27, finding 9; seen:
``filesystem error: status: Permission denied [/root/.cache/mavsdk/component_metadata]``).
A missing home or one that is a file is fine: MAVSDK logs an error and runs without the cache.

:func:`ensure_usable_home` runs before the first ``Mavsdk`` is made: when ``$HOME`` would make
MAVSDK abort, it points ``$HOME`` (of this process) at a directory that works
(``$CACHE_DIRECTORY`` from systemd's ``CacheDirectory=``, else ``$STATE_DIRECTORY``, else a
new private temporary directory) and logs one warning that says why.
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import MutableMapping
from pathlib import Path

_CACHE = Path(".cache") / "mavsdk" / "component_metadata"


def home_problem(home: str | None) -> str | None:
    """Why MAVSDK would abort with this ``$HOME`` (the OS error on the path it looks at), or
    None when it would not (a usable home, a missing one, none at all)."""
    if not home:
        return None
    base = Path(home)
    for path in (base, base / ".cache", base / ".cache" / "mavsdk", base / _CACHE):
        try:
            path.stat()
        except (FileNotFoundError, NotADirectoryError):
            return None  # std::filesystem::status reports "not found" without throwing
        except OSError as exc:
            return f"{path}: {exc.strerror or exc}"
    return None


def ensure_usable_home(
    logger: logging.Logger, environ: MutableMapping[str, str] = os.environ
) -> str | None:
    """Make ``environ["HOME"]`` one MAVSDK does not abort on (module docstring).

    Returns:
        The new home when it was changed, else None.
    """
    problem = home_problem(environ.get("HOME"))
    if problem is None:
        return None
    new = ""
    for key in ("CACHE_DIRECTORY", "STATE_DIRECTORY"):
        for candidate in environ.get(key, "").split(":"):
            if candidate and home_problem(candidate) is None and os.access(candidate, os.W_OK):
                new = candidate
                break
        if new:
            break
    if not new:
        new = tempfile.mkdtemp(prefix="companion-mavsdk-")
    old = environ.get("HOME", "")
    environ["HOME"] = new
    logger.warning(
        "HOME=%s cannot be used by MAVSDK (%s; its native library would abort the service): "
        "HOME is %s for this process (its MAVLink metadata cache goes there)",
        old,
        problem,
        new,
    )
    return new
