"""Where the package reads and writes outside the caller's folders: the cache, the models, git.

* The demonstration cache lives in ``$TASKMP_CACHE_DIR`` if set, else in the user cache directory
  (``platformdirs.user_cache_dir("taskmp_drake")``, e.g. ``~/.cache/taskmp_drake`` on Linux) —
  never inside the installed package, which may be read-only and is shared by every user.
* Model files are package data of ``taskmp_drake.models`` (the repository's top-level ``models/``
  folder, mapped to that package by ``pyproject.toml``), found through ``importlib.resources``, so
  an installed wheel and a source checkout resolve them the same way.
* The git commit is recorded only when the package runs from a git checkout; an installed
  package never calls git.
"""

import os
from pathlib import Path

__all__ = ["cache_dir", "models_dir", "source_checkout", "git_commit"]

_APP = "taskmp_drake"


def cache_dir():
    """The demonstration cache folder (not created here): ``$TASKMP_CACHE_DIR`` or the user cache."""
    env = os.environ.get("TASKMP_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    try:
        from platformdirs import user_cache_dir
    except ImportError:  # platformdirs is a dependency; this keeps a broken install usable
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        return Path(base) / _APP
    return Path(user_cache_dir(_APP, appauthor=False))


def models_dir():
    """Folder holding the shipped model files (``*.sdf``), as a filesystem path."""
    from importlib.resources import files

    try:
        return Path(str(files("taskmp_drake.models")))
    except ModuleNotFoundError:
        # an editable install made before models/ became package data: the checkout still has it
        root = Path(__file__).resolve().parent.parent
        if (root / "models").is_dir():
            return root / "models"
        raise


def source_checkout():
    """The repository root when the package is imported from a git checkout, else ``None``."""
    root = Path(__file__).resolve().parent.parent
    if (root / ".git").exists() and (root / "pyproject.toml").is_file():
        return root
    return None


def git_commit():
    """``git rev-parse HEAD`` of the source checkout, or ``None`` (installed package, no git)."""
    root = source_checkout()
    if root is None:
        return None
    try:
        import subprocess

        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None
