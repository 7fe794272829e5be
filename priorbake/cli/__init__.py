"""The command line: the only package that talks to the terminal.

One module per command; each parses its options, calls the library and prints.
Errors become one ``Error: ...`` line (exit 2 for bad input, 1 when a run had
failed views, 130 when interrupted).
"""

from __future__ import annotations

import importlib

import click

from priorbake import __version__
from priorbake.cli.common import interrupted
from priorbake.entry import interrupt_cause

__all__ = ["main"]

#: command -> (module, function). A command's module is imported when the command is
#: looked up (to run it, or for --help), so `priorbake run` does not import the others.
_COMMANDS = {
    "confidence": ("priorbake.cli.confidence", "confidence"),
    "demo": ("priorbake.cli.demo", "demo"),
    "eval": ("priorbake.cli.evaluation", "eval_"),
    "export": ("priorbake.cli.export", "export"),
    "inspect": ("priorbake.cli.inspection", "inspect"),
    "models": ("priorbake.cli.models", "models"),
    "plan": ("priorbake.cli.plan", "plan"),
    "run": ("priorbake.cli.run", "run"),
    "status": ("priorbake.cli.status", "status"),
}


class _Main(click.Group):
    """The command group; Ctrl-C or SIGTERM at any moment of a command is one line, exit 130/143
    (click would print ``Aborted!`` and exit 1)."""

    def list_commands(self, ctx):
        return sorted({*self.commands, *_COMMANDS})

    def get_command(self, ctx, cmd_name):
        if cmd_name not in self.commands and cmd_name in _COMMANDS:
            module, name = _COMMANDS[cmd_name]
            self.add_command(getattr(importlib.import_module(module), name), cmd_name)
        return self.commands.get(cmd_name)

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
