"""Public names of a package, imported on first use (PEP 562), so that importing a package stays cheap.

A node that needs only `ninode_ros.interface` does not load JAX because `ninode_ros/__init__.py` names the
controllers; the names a user imports are still listed in one place, each package's `__init__.py`.
"""
import importlib


def lazy_exports(package: str, names: dict[str, str]):
    """(__all__, __getattr__, __dir__) for `package` whose public `names` map to the submodule (relative, e.g.
    'controllers' or 'model.controllers') that defines each. An unknown name raises AttributeError as usual."""

    def __getattr__(name: str):
        if name not in names:
            raise AttributeError(f'module {package!r} has no attribute {name!r}')
        return getattr(importlib.import_module(f'{package}.{names[name]}'), name)

    def __dir__():
        return sorted(names)

    return sorted(names), __getattr__, __dir__
