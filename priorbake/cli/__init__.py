"""The command line: the only package that talks to the terminal.

One module per command; each parses its options, calls the library and prints.
Errors become one ``Error: ...`` line (exit 2 for bad input, 1 when a run had
failed views, 130 when interrupted).
"""

from __future__ import annotations

import click

from priorbake import __version__
from priorbake.cli.common import interrupted
from priorbake.cli.confidence import confidence
from priorbake.cli.demo import demo
from priorbake.cli.evaluation import eval_
from priorbake.cli.export import export
from priorbake.cli.inspection import inspect
from priorbake.cli.models import models
from priorbake.cli.plan import plan
from priorbake.cli.run import run
from priorbake.cli.status import status
from priorbake.entry import interrupt_cause

__all__ = ["main"]


class _Main(click.Group):
    """The command group; Ctrl-C or SIGTERM at any moment of a command is one line, exit 130/143
    (click would print ``Aborted!`` and exit 1)."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt as exc:
            raise interrupted(exc) from None
        except ImportError as exc:
            cause = interrupt_cause(exc)
            if cause is None:
                raise
            raise interrupted(cause) from None


@click.group(
    cls=_Main,
    context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100},
)
@click.version_option(__version__, prog_name="priorbake")
def main() -> None:
    """Bake geometric priors (depth, normals, confidence) for Gaussian-splatting trainers."""


for _command in (run, plan, inspect, status, confidence, export, eval_, demo, models):
    main.add_command(_command)
