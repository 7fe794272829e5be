"""What every command shares: the consoles, error mapping, progress columns."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from contextlib import contextmanager

import click
from rich.console import Console
from rich.progress import Task, TextColumn
from rich.text import Text

from priorbake.errors import InputError, PriorbakeError, RunFailed

__all__ = ["DEVICES", "Interrupted", "RateColumn", "UserError", "console", "out", "user_errors"]

console = Console(stderr=True, highlight=False)
# Wide enough for the eval table; a terminal wider than this gets its own width.
out = Console(
    highlight=False, soft_wrap=True, width=max(160, shutil.get_terminal_size((160, 24)).columns)
)


class UserError(click.ClickException):
    """Bad input: one line, exit code 2."""

    exit_code = 2


class Interrupted(click.ClickException):
    """Ctrl-C: what was written is kept; exit code 130 as for SIGINT."""

    exit_code = 130


@contextmanager
def user_errors() -> Iterator[None]:
    """Turn the library's errors into one ``Error: ...`` line and its exit code."""
    try:
        yield
    except InputError as exc:
        raise UserError(str(exc)) from None
    except RunFailed as exc:
        raise click.ClickException(str(exc)) from None
    except PriorbakeError as exc:
        raise UserError(str(exc)) from None


DEVICES = ["auto", "cpu", "cuda", "tensorrt", "coreml", "dml"]


def _views_per_second(task) -> str:
    speed = task.finished_speed or task.speed
    return f"{speed:.2f} views/s" if speed else "- views/s"


class RateColumn(TextColumn):
    """Views per second of a rich progress task."""

    def __init__(self) -> None:
        super().__init__("")

    def render(self, task: Task) -> Text:
        return Text(_views_per_second(task))
