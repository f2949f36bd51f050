"""Plugins by entry point: the device backends and the learning laws, found by name among the
installed distributions (importlib.metadata), as pluginlib finds ros2_control's exported components.

Two entry-point groups, each entry ``name = module:Class``:

* ``pam_ws.backends``: a :class:`pam_hardware.backend.DeviceBackend` subclass (its ``parameters``
  table, ``from_parameters``, ``capabilities``); plant_node's ``backend`` names it.
* ``pam_ws.controllers``: a :class:`pam_core.ilc.controllers.base.Controller` subclass whose
  ``name`` is the entry's name (its ``PARAMS`` table); ilc_node's ``controller``, pam_offline's
  ``--controller``, pam_study's and pam_conformance's controllers name it.

The built-in ones are entries of their own packages (pam_core, pam_hardware: setup.py) like any
other.  A group reads the installed names once per process (one pass over the distributions'
entry-point files: tens of milliseconds) and imports a class the first time its name is asked for,
then keeps it.  Refused with a :class:`PluginError` (a ValueError), in one line naming the
installed ones: a name that is not installed (:class:`UnknownPlugin`, also a KeyError, so that
``get`` answers None), a name two distributions register (naming both), a class that fails to
import (with the import error) or is not what its group holds.
"""
from __future__ import annotations

from collections.abc import Mapping
from importlib import metadata

from pam_core.params import quote

BACKENDS_GROUP = "pam_ws.backends"
CONTROLLERS_GROUP = "pam_ws.controllers"


def one_line(text) -> str:
    """``text`` with every run of white space (new lines too) as one space."""
    return " ".join(str(text).split())


class PluginError(ValueError):
    """A plugin name refused.  ``detail``: the reason without the leading name, for a caller that
    names the choice itself (``controller='x': <detail>``)."""

    def __init__(self, head: str, detail: str):
        super().__init__(f"{head}: {detail}")
        self.detail = detail


class UnknownPlugin(PluginError, KeyError):
    """A name that no installed distribution registers in the group."""

    def __str__(self) -> str:           # KeyError's would quote the message
        return self.args[0]


def origin(entry) -> str:
    """``module:Class`` of ``entry`` and the distribution that registers it."""
    dist = getattr(entry, "dist", None)
    return f"{entry.value} (from {dist.name} {dist.version})" if dist is not None else entry.value


class PluginGroup(Mapping):
    """The classes of one entry-point group by name (a read-only mapping: ``in``, iteration and
    ``names()`` import nothing; ``[name]`` imports that one).  ``check(name, cls)`` returns what
    is wrong with a loaded class (None when it is fit)."""

    def __init__(self, group: str, what: str, check):
        self.group, self.what, self._check = group, what, check
        self._entries = None
        self._loaded = {}

    def entries(self) -> dict:
        """name -> the distinct entries registering it (more than one: installed twice)."""
        if self._entries is None:
            found = {}
            for entry in metadata.entry_points(group=self.group):
                same = found.setdefault(entry.name, [])
                if all(e.value != entry.value for e in same):   # one module:Class found twice is one plugin
                    same.append(entry)
            self._entries = found
        return self._entries

    def refresh(self) -> None:
        """Read the installed names again at the next lookup (after sys.path changed)."""
        self._entries, self._loaded = None, {}

    def names(self) -> tuple:
        return tuple(sorted(self.entries()))

    def installed(self) -> str:
        return f"installed ({self.group}): {', '.join(self.names()) or 'none'}"

    def __contains__(self, name) -> bool:
        return isinstance(name, str) and name in self.entries()

    def __iter__(self):
        return iter(self.names())

    def __len__(self) -> int:
        return len(self.entries())

    def __getitem__(self, name):
        cls = self._loaded.get(name) if isinstance(name, str) else None
        if cls is not None:
            return cls
        found = self.entries().get(name) if isinstance(name, str) else None
        if not found:
            raise UnknownPlugin(f"unknown {self.what} {quote(name)}", f"must be one of the {self.installed()}")
        head = f"{self.what} {name!r}"
        if len(found) > 1:
            raise PluginError(head, f"registered twice, by {' and by '.join(origin(e) for e in found)}; "
                              f"{self.installed()}")
        try:
            cls = found[0].load()
        except Exception as exc:          # any failure of the plugin's import is its refusal
            raise PluginError(head, f"{origin(found[0])} cannot be imported: {type(exc).__name__}: "
                              f"{one_line(exc)}; {self.installed()}") from exc
        problem = self._check(name, cls)
        if problem:
            raise PluginError(head, f"{origin(found[0])} {problem}; {self.installed()}")
        self._loaded[name] = cls
        return cls
