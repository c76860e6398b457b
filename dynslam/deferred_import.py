"""Importing a package with some of its submodules loaded only at their first use.

Open3D's `import open3d` loads open3d.ml (scikit-learn, pandas) and draw_plotly (Dash, Plotly),
which dynslam never uses: most of the import's CPU, and more at the interpreter's exit
(dynslam.mapping defers them with ``import_deferring``).
"""

from __future__ import annotations

import os
import sys
import types


class _DeferredModule(types.ModuleType):
    """A module whose code runs at the first use of an attribute it does not have yet (the
    import statement itself only finds it in sys.modules). Unlike importlib.util.LazyLoader,
    the import machinery's own look-ups (__spec__, __path__, ...) do not load it."""

    def __getattr__(self, name):
        if name.startswith("__") and name.endswith("__"):
            raise AttributeError(name)
        if not _load(self):
            raise AttributeError(f"module {self.__name__!r} has no attribute {name!r}")
        return getattr(self, name)


def _load(module: _DeferredModule) -> bool:
    """Run a deferred module's real code into the same module object, once; False if it ran before."""
    loader = module.__dict__.pop("_deferred_loader", None)
    if loader is None:
        return False
    loader.exec_module(module)
    return True


def _deferred_function(module: _DeferredModule, name: str):
    """A stand-in for ``module.name`` (a function) that loads the module at its first call."""
    def call(*args, **kwargs):
        _load(module)
        return getattr(module, name)(*args, **kwargs)

    call.__name__ = call.__qualname__ = name
    call.__doc__ = f"{module.__name__}.{name}, loaded at the first call."
    return call


def import_deferring(package: str, deferred: dict[str, tuple[str, ...]]):
    """Import ``package`` with its submodules ``deferred`` (name -> the function names the package
    takes from it) loaded only when first used. A submodule that cannot be found that way (another
    layout, another version) is imported as usual. Returns the package."""
    import importlib
    import importlib.machinery

    if package in sys.modules:
        return sys.modules[package]
    spec = importlib.machinery.PathFinder.find_spec(package)
    placed = []
    if spec is not None and spec.submodule_search_locations:
        for name, functions in deferred.items():
            locations = list(spec.submodule_search_locations)
            for part in name.split(".")[1:-1]:
                locations = [os.path.join(loc, part) for loc in locations]
            sub = importlib.machinery.PathFinder.find_spec(name, locations)
            if sub is None or sub.loader is None or name in sys.modules:
                continue
            module = _DeferredModule(name)
            module.__spec__, module.__loader__, module.__file__ = sub, sub.loader, sub.origin
            module.__package__ = name if sub.submodule_search_locations is not None else name.rpartition(".")[0]
            if sub.submodule_search_locations is not None:
                module.__path__ = sub.submodule_search_locations
            module._deferred_loader = sub.loader
            for fn in functions:
                setattr(module, fn, _deferred_function(module, fn))
            sys.modules[name] = module
            placed.append(name)
    try:
        top = importlib.import_module(package)
    except BaseException:
        for name in placed:
            if isinstance(sys.modules.get(name), _DeferredModule):
                del sys.modules[name]
        raise
    for name in placed:  # as the import system binds a loaded submodule to its parent
        parent, _, child = name.rpartition(".")
        if parent in sys.modules and not hasattr(sys.modules[parent], child):
            setattr(sys.modules[parent], child, sys.modules[name])
    return top
