"""The ``tehor`` Typer app: global options, error handling and exit codes, subcommand registration.

Exit codes: 0 ok, 1 a stage failed, 2 usage / bad input, 3 optional dependency or weights missing,
130 interrupted.  User errors print one line (``error: …`` plus a hint); ``--verbose`` adds tracebacks.
"""

from __future__ import annotations

import importlib
import traceback

import typer
from typer.core import TyperGroup

from stages.base import TehorError
from tehor_cli.console import STATE, console

# subcommand modules in help order; each exposes register(app)
COMMANDS = [
    "caption", "init_human", "init_object", "inpaint_bg", "optimize", "to_mesh", "evaluate",
    "run", "status", "demo",
]


class TehorGroup(TyperGroup):
    """Turns TehorError into a one-line message and its exit code; other errors into exit 1."""

    def list_commands(self, ctx) -> list[str]:  # keep registration order in --help
        return list(self.commands)

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except TehorError as e:
            if STATE["verbose"]:
                console.print(traceback.format_exc(), markup=False)
            console.print(f"[bold red]error:[/] {e}", markup=True, highlight=False)
            if e.hint:
                console.print(f"  hint: {e.hint}")
            raise typer.Exit(e.exit_code) from None
        except KeyboardInterrupt:
            console.print("[yellow]interrupted[/] (the workspace keeps its previous state)")
            raise typer.Exit(130) from None
        except Exception as e:
            if type(e).__module__.startswith(("typer", "click")):  # --help, usage errors, typer.Exit
                raise
            if STATE["verbose"]:
                console.print(traceback.format_exc(), markup=False)
            console.print(
                f"[bold red]error:[/] internal error: {type(e).__name__}: {e} (rerun with --verbose for the traceback)",
                highlight=False,
            )
            raise typer.Exit(1) from None


app = typer.Typer(
    cls=TehorGroup,
    name="tehor",
    help="Text-guided 3D human–object reconstruction from a single image (TeHOR).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


@app.callback()
def _global(
    verbose: bool = typer.Option(False, "--verbose", "-v", help="show stage logs and tracebacks"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="only errors and results"),
) -> None:
    STATE["verbose"] = verbose
    STATE["quiet"] = quiet and not verbose


for _name in COMMANDS:
    importlib.import_module(f"tehor_cli.commands.{_name}").register(app)


def main() -> None:
    app()
