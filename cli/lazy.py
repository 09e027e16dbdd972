"""A click group whose commands are registered only when one of them is looked up (click's "lazily loading
subcommands" pattern): ``scalescope --help`` lists every command from :class:`LazyGroup`'s registry (name, the
``module:function`` that registers it, its one-line help) without importing any command's module, and
``scalescope upload`` imports the upload command's module and nothing else.

``group.commands`` stays a mapping of every command: looking one up (``group.commands["analyze"]``, iterating
its items) registers it first, so callers and tests that read it see the same commands as before.
"""

from __future__ import annotations

from collections.abc import Iterator, MutableMapping
from importlib import import_module
from typing import Any, NamedTuple

import click


class Lazy(NamedTuple):
    """Where a command comes from: ``loaders``, each ``module:function``, a function that takes the group and
    registers the command (with the others of its module) on it; ``summary``: the first sentence of the command's
    help, which ``--help`` of the group shortens exactly as click shortens the command's own help
    (tests/unit/test_cli_start.py checks the two agree)."""

    loaders: tuple[str, ...]
    summary: str


class LazyCommands(MutableMapping):
    """``group.commands``: the registered commands, plus the registry's names, each registered on first look-up."""

    def __init__(self, group: click.Group, registry: dict[str, Lazy]) -> None:
        self._group = group
        self._registry = registry
        self._loaded: dict[str, click.Command] = {}
        self._called: set[str] = set()

    def _load(self, name: str) -> None:
        for loader in self._registry[name].loaders:
            if loader not in self._called:
                self._called.add(loader)
                module, function = loader.split(":")
                getattr(import_module(module), function)(self._group)

    def __getitem__(self, name: str) -> click.Command:
        if name not in self._loaded and name in self._registry:
            self._load(name)
        return self._loaded[name]

    def __setitem__(self, name: str, command: click.Command) -> None:
        self._loaded[name] = command

    def __delitem__(self, name: str) -> None:
        del self._loaded[name]
        self._registry.pop(name, None)

    def __iter__(self) -> Iterator[str]:
        return iter(dict.fromkeys([*self._registry, *self._loaded]))

    def __len__(self) -> int:
        return len(set(self._registry) | set(self._loaded))

    def __contains__(self, name: object) -> bool:
        return name in self._registry or name in self._loaded

    def is_loaded(self, name: str) -> bool:
        return name in self._loaded

    def placeholder(self, name: str) -> click.Command:
        """A command with the registry's summary as its help: its one-line help is the real command's."""
        return click.Command(name, help=self._registry[name].summary)


class LazyGroup(click.Group):
    """A :class:`click.Group` whose registry's commands are imported only when run, or when their help is shown."""

    def __init__(self, *args: Any, lazy: dict[str, Lazy] | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        eager = self.commands
        self.commands = LazyCommands(self, dict(lazy or {}))
        self.commands.update(eager)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        """As :meth:`click.Group.format_commands`, an unloaded command's line from its registry summary."""
        rows: list[tuple[str, str | None]] = []
        for name in self.list_commands(ctx):
            if self.commands.is_loaded(name):
                command = self.commands[name]
                if not command.hidden:
                    rows.append((name, command))
            else:
                rows.append((name, None))
        if not rows:
            return
        limit = formatter.width - 6 - max(len(name) for name, _ in rows)
        lines = [(name, (command or self.commands.placeholder(name)).get_short_help_str(limit))
                 for name, command in rows]
        with formatter.section("Commands"):
            formatter.write_dl(lines)
