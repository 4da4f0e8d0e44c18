"""A module imported on its first attribute access.

Modules that are read for their configurations -- the study modules, whose ``Config`` classes
build ``taskmp study --help`` -- name the estimator modules they run with through this, so
reading a configuration imports no scikit-learn, Drake or matplotlib.
"""

from importlib import import_module


class LazyModule:
    """Stands for module ``name``: attribute reads, writes and deletions go to the module,
    which is imported (thread-safely, by the import system) on the first of them."""

    __slots__ = ("_name",)

    def __init__(self, name):
        object.__setattr__(self, "_name", name)

    def _module(self):
        return import_module(object.__getattribute__(self, "_name"))

    def __getattr__(self, attr):
        return getattr(self._module(), attr)

    def __setattr__(self, attr, value):
        setattr(self._module(), attr, value)

    def __delattr__(self, attr):
        delattr(self._module(), attr)

    def __repr__(self):
        return f"<lazy module {object.__getattribute__(self, '_name')!r}>"
