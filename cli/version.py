"""``--version`` for every onebev command, read from the installed distribution (``onebev 0.2.0``).

The version is written once, in ``pyproject.toml``; the commands, like the manifest's ``tool.version``,
read it back from the installed package metadata, so the two cannot disagree.
"""

from __future__ import annotations

import click

DISTRIBUTION = "onebev"

version_option = click.version_option(package_name=DISTRIBUTION, message="%(package)s %(version)s",
                                      help="Print the onebev version and exit.")
"""Decorator adding ``--version`` to a top-level command or group (never to a subcommand: ``onebev-build
nuscenes --version`` names the dataset version)."""
