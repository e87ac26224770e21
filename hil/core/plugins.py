"""The one plug-in loader: a name resolves to a built-in, an installed entry point, or a
``module:attr`` path, in that order (python-can's `Bus(interface=...)` idea).

Transports (`hil.transports`), plant drivers (`hil.plant_drivers`) and subcommands
(`hil.commands`) are all found this way, so a plug-in of each kind installs the same way: an
entry point in its own distribution's metadata. A plug-in that fails to import is reported as
a `ConfigError` naming it, never as a crash of the loader's caller.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from hil.core.errors import ConfigError

__all__ = ["installed", "names", "load_named", "load_path"]


def installed(group: str) -> dict[str, EntryPoint]:
    """The entry points of `group`, by name."""
    return {ep.name: ep for ep in entry_points(group=group)}


def names(group: str, builtin: Mapping[str, str]) -> list[str]:
    """Every name a plug-in of `group` can be chosen by: built-in ones and installed ones."""
    return sorted(set(builtin) | set(installed(group)))


def load_path(path: str, what: str) -> Any:
    """The object that ``module:attr`` names."""
    module, _, attr = path.partition(":")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"{what}: cannot load {path}: {exc}") from exc


def load_named(name: str, group: str, builtin: Mapping[str, str], *, kind: str,
               base: type | None = None, paths: bool = False) -> Any:
    """The object registered as `name`: in `builtin` (name -> ``module:attr``, imported only
    now, so choosing `tcp` never imports zenoh), then among `group`'s entry points, then, with
    `paths`, as a ``module:attr`` path. With `base`, the object must be a subclass of it.
    `kind` names the plug-in in errors ("transport", "plant driver")."""
    if name in builtin:
        obj = load_path(builtin[name], f"{kind} {name!r}")
    else:
        plugin = installed(group).get(name)
        if plugin is not None:
            try:
                obj = plugin.load()
            except Exception as exc:  # a broken plug-in must not look like a crash of ours
                raise ConfigError(f"{kind} plug-in {name!r} ({plugin.value}) failed to load: "
                                  f"{exc}") from exc
        elif paths and ":" in name:
            obj = load_path(name, f"{kind} {name!r}")
        else:
            hint = " (or give module:Class)" if paths else ""
            raise ConfigError(f"unknown {kind} {name!r}; available: "
                              f"{', '.join(names(group, builtin))}{hint}")
    if base is not None and not (isinstance(obj, type) and issubclass(obj, base)):
        raise ConfigError(f"{kind} {name!r} resolves to {obj!r}, which is not a "
                          f"{base.__name__} subclass")
    return obj
