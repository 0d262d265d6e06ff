"""``onebev-summary``: parameters per component of a model preset."""

from __future__ import annotations

import click

from cli.errors import OneLineCommand
from cli.version import version_option
from onebev_model.model_config import list_presets
from onebev_model.summary import format_table, preset_parameter_table


@click.command(cls=OneLineCommand)
@version_option
@click.argument("preset", type=click.Choice(list_presets()))
def main(preset: str) -> None:
    """Print the parameter count of each component of the model PRESET and the total."""
    click.echo(format_table(preset_parameter_table(preset)))
