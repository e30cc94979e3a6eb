"""Registries by name: the one extension mechanism for solvers, methods, plants and cases.

A registry maps a name to an entry (a factory or a small dataclass). Looking up an unknown
name raises :class:`UnknownNameError` listing the known names, so a typo never silently
becomes a default. Built-in entries are registered where they are defined; an extension is a
module with a ``register(registry)`` function, named once in the registry's ``modules``
(imported on first lookup, so optional dependencies load only when used). A test registers a
toy entry with :meth:`Registry.temporary`.
"""

from __future__ import annotations

import contextlib
import importlib
from collections.abc import Callable, Hashable, Iterator
from typing import Generic, TypeVar

from hcci_mpc.exceptions import HcciMpcError

T = TypeVar("T")


class UnknownNameError(HcciMpcError, KeyError):
    """A name that is not in a registry (the message lists the known names)."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class Registry(Generic[T]):
    """An ordered name -> entry map; ``loader`` fills it on first use (for optional imports)."""

    def __init__(self, kind: str, modules: tuple[str, ...] = (), error: type[UnknownNameError] = UnknownNameError) -> None:
        self.kind = kind
        self._entries: dict[Hashable, T] = {}
        self._modules = modules  # extension modules, each with register(registry); loaded on first lookup
        self._error = error

    def _loaded(self) -> dict[Hashable, T]:
        if self._modules:
            modules, self._modules = self._modules, ()
            for name in modules:
                self._load(name)
        return self._entries

    def _load(self, module: str) -> None:
        """Import an extension module and call its ``register(registry)``."""
        loader: Callable[[Registry[T]], None] = importlib.import_module(module).register
        loader(self)

    def register(self, name: Hashable, entry: T) -> T:
        """Add ``entry`` under ``name`` (a second entry of the same name is an error)."""
        if name in self._entries:
            raise HcciMpcError(f"{self.kind} {name!r} is registered twice")
        self._entries[name] = entry
        return entry

    def get(self, name: Hashable) -> T:
        entries = self._loaded()
        if name not in entries:
            known = ", ".join(str(k) for k in entries)
            raise self._error(f"unknown {self.kind} {name!r}; available: {known}")
        return entries[name]

    def names(self) -> list[Hashable]:
        return list(self._loaded())

    def items(self) -> list[tuple[Hashable, T]]:
        return list(self._loaded().items())

    def __contains__(self, name: object) -> bool:
        return name in self._loaded()

    def __iter__(self) -> Iterator[Hashable]:
        return iter(list(self._loaded()))

    def __len__(self) -> int:
        return len(self._loaded())

    @contextlib.contextmanager
    def temporary(self, name: Hashable, entry: T) -> Iterator[T]:
        """Register ``entry`` for the duration of a ``with`` block (tests, experiments)."""
        self._loaded()
        self.register(name, entry)
        try:
            yield entry
        finally:
            self._entries.pop(name, None)

    @contextlib.contextmanager
    def temporary_module(self, module: str) -> Iterator[list[Hashable]]:
        """Load an extension module for a ``with`` block exactly as if it were named in ``modules`` (the test of
        "one file and one line"); yields the names it registered, which are removed afterwards."""
        before = set(self._loaded())
        self._load(module)
        added = [n for n in self._entries if n not in before]
        try:
            yield added
        finally:
            for name in added:
                self._entries.pop(name, None)

    @contextlib.contextmanager
    def swapped(self, name: Hashable, entry: T) -> Iterator[T]:
        """``entry`` in place of the registered ``name`` for a ``with`` block (a benchmark's fault injection)."""
        entries = self._loaded()
        if name not in entries:
            raise self._error(f"unknown {self.kind} {name!r}; available: {', '.join(str(k) for k in entries)}")
        old = entries[name]
        entries[name] = entry
        try:
            yield entry
        finally:
            entries[name] = old
