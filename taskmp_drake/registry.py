"""One extension mechanism: a named registry of the things a user may add.

Gates, tasks, arm models, demonstrator models and studies are each one :class:`Registry`. Adding
one is one entry, made where the thing is defined::

    from taskmp_drake.tasks import TASKS

    @TASKS.register("my-task")
    class MyTask(Task):
        ...

A registry is a ``dict`` (name -> entry), so reading it needs nothing new: ``name in TASKS``,
``TASKS[name]``, ``sorted(TASKS)``. What it adds: :meth:`Registry.register` refuses a name twice
(two modules defining the same name is a bug, not an override), and :meth:`Registry.get` names the
registered entries when a name is unknown. Entries may be given lazily as ``"module:attribute"``
strings (imported on first use, so reading the names loads no heavy module).
"""

from importlib import import_module

__all__ = ["Registry", "resolve"]

_RAISE = object()  # get()'s default: an unknown name is an error


def resolve(entry):
    """``entry`` itself, or the object a lazy ``"module:attribute"`` string names (imported now)."""
    if isinstance(entry, str) and ":" in entry:
        module, attr = entry.split(":", 1)
        return getattr(import_module(module), attr)
    return entry


class Registry(dict):
    """Name -> entry, for one kind of extension (``kind`` names it in error messages)."""

    def __init__(self, kind, entries=()):
        super().__init__()
        self.kind = kind
        for name, entry in dict(entries).items():
            self.register(name, entry)

    def register(self, name, entry=None):
        """Add ``entry`` under ``name``; without ``entry``, a decorator that adds what it wraps.

        Raises ValueError when ``name`` is not a non-empty string or is registered already."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"a {self.kind} name must be a non-empty string, got {name!r}")

        def add(obj):
            if name in self:
                raise ValueError(f"{self.kind} {name!r} is registered already")
            super(Registry, self).__setitem__(name, obj)
            return obj

        return add if entry is None else add(entry)

    def get(self, name, default=_RAISE):
        """The entry of ``name`` (a lazy ``"module:attribute"`` entry imported now).

        Unlike ``dict.get``, an unknown name raises ValueError naming the registered ones unless
        a ``default`` is given (``get(name, None)`` is ``dict.get``)."""
        if name not in self:
            if default is not _RAISE:
                return default
            raise ValueError(f"unknown {self.kind} {name!r}; expected one of "
                             f"{', '.join(sorted(self))}")
        return resolve(self[name])

    def __setitem__(self, name, entry):
        self.register(name, entry)

    def update(self, other=(), **kw):
        for name, entry in dict(other, **kw).items():
            self.register(name, entry)
