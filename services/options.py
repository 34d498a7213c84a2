"""Service command-line options, declared once: the flag, its help, and the config field it overrides.

Every service option is a shortcut for a config override (``--scene room`` is ``--set mujoco.scene=room``),
so a service declares each one as an :class:`Option` and :func:`wire` turns the table into the two hooks
``services/cli.py`` looks for in a service module::

    OPTIONS = (
        Option("--hardware", "backend: mujoco (default), sim-can or hardware", "backend",
               choices=("mujoco", "sim-can", "hardware")),
        Option("--no-guidance", "ablation: w/o guidance", {"channels.guidance": False}),
    )
    add_arguments, overrides_from_args = wire(OPTIONS)

The CLI applies the overrides over the config file and ``--set``, then validates the whole config, so an
option never needs its own checks. The common network options of every service (``--robot-id``,
``--connect``, ...) are a table of the same kind in ``services/cli.py``. New services (recorder, policy)
declare theirs here the same way rather than writing argparse and override code of their own.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

AddArguments = Callable[[argparse.ArgumentParser], None]
Overrides = Callable[[argparse.Namespace], dict[str, Any]]


@dataclass(frozen=True)
class Option:
    """One flag. ``sets`` is the dotted config key that takes the flag's value, or, for a switch (a flag
    without a value), the overrides it applies when given."""

    flag: str
    help: str
    sets: str | Mapping[str, Any]
    choices: tuple[str, ...] | None = None
    type: Callable[[str], Any] | None = None
    metavar: str | None = None
    repeat: bool = False  # may be given several times; the config field gets the list

    @property
    def dest(self) -> str:
        return self.flag.lstrip("-").replace("-", "_")

    @property
    def switch(self) -> bool:
        return not isinstance(self.sets, str)

    def add_to(self, parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
        if self.switch:
            parser.add_argument(self.flag, action="store_true", dest=self.dest, help=self.help)
            return
        kwargs: dict[str, Any] = {"dest": self.dest, "help": self.help}
        if self.choices is not None:
            kwargs["choices"] = self.choices
        if self.type is not None:
            kwargs["type"] = self.type
        if self.metavar is not None:
            kwargs["metavar"] = self.metavar
        if self.repeat:
            kwargs.update(action="append", default=None)
        parser.add_argument(self.flag, **kwargs)

    def overrides(self, args: argparse.Namespace) -> dict[str, Any]:
        value = getattr(args, self.dest, None)
        if self.switch:
            return dict(self.sets) if value else {}  # type: ignore[arg-type]
        if value is None or value == "":
            return {}
        assert isinstance(self.sets, str)
        return {self.sets: list(value) if self.repeat else value}


def wire(options: tuple[Option, ...], group: str | None = None) -> tuple[AddArguments, Overrides]:
    """The ``add_arguments`` and ``overrides_from_args`` hooks of a service module, from its option table."""

    def add_arguments(parser: argparse.ArgumentParser) -> None:
        target = parser.add_argument_group(group) if group else parser
        for opt in options:
            opt.add_to(target)

    def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for opt in options:
            out.update(opt.overrides(args))
        return out

    return add_arguments, overrides_from_args
