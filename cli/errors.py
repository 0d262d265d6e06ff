"""How every command reports a refused input: one ``Error:`` line, never a traceback or a usage block.

A refused flag value exits with status 2: click's own checks, the commands' own (:class:`BadFlag`) and a library
:class:`ConfigError`, shown under the flag its field came from (``--flag VALUE: why``). Any other library error, a
bad input file or folder included (``PATH: why``), exits with status 1. Commands check their flags before writing
anything.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import click

from stitcher.errors import ConfigError, OneBevError
from stitcher.formats.shards import read_manifest


class BadFlag(click.ClickException):
    """A refused flag value: ``Error: --flag ...`` on one line, exit status 2 (as click's usage errors)."""

    exit_code = 2


def flag_of(field: str, flags: Mapping[str, str] | None = None) -> str:
    """The flag a configuration field is set by: ``flags[field]``, else ``--`` + the field with dashes."""
    return (flags or {}).get(field) or "--" + field.replace("_", "-")


def user_error(error: OneBevError, flags: Mapping[str, str] | None = None) -> click.ClickException:
    """The one-line CLI error for a library error: a refused flag value (exit 2) or a bad input (exit 1).

    ``flags`` names the flag of each :class:`ConfigError` field whose flag is not the field's own name.
    """
    if isinstance(error, ConfigError):
        value = "" if error.value is None else f" {error.value}"
        return BadFlag(f"{flag_of(error.field, flags)}{value}: {error.reason}")
    return click.ClickException(str(error))


def _one_line(error: click.UsageError) -> click.ClickException:
    """Click's usage error as a single line (no usage text, no help hint); help requests pass through."""
    if isinstance(error, click.exceptions.NoArgsIsHelpError):
        return error
    return BadFlag(error.format_message())


class _OneLineParsing:
    """Turns the usage errors raised while a command parses its flags into :class:`BadFlag`."""

    def make_context(self, info_name, args, parent=None, **extra) -> click.Context:
        try:
            return super().make_context(info_name, args, parent=parent, **extra)
        except click.UsageError as error:
            raise _one_line(error) from None


class OneLineCommand(_OneLineParsing, click.Command):
    """A command whose flag errors (unknown, missing, out of range) are one line with exit status 2."""


class OneLineGroup(_OneLineParsing, click.Group):
    """A command group whose own and whose subcommands' flag errors are one line with exit status 2."""

    command_class = OneLineCommand

    def resolve_command(self, ctx, args):
        try:
            return super().resolve_command(ctx, args)
        except click.UsageError as error:
            raise _one_line(error) from None


def check_split(out_dir: Path, split: str, flag: str = "--split") -> None:
    """Refuse, naming ``flag``, a split the shard folder ``out_dir`` does not have (before anything is written)."""
    splits = read_manifest(out_dir)["splits"]
    if split not in splits:
        raise BadFlag(f"{flag} {split}: {out_dir} has no such split (has: {', '.join(sorted(splits)) or 'none'})")
