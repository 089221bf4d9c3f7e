"""The ``cmr`` command line.

The CLI is thin: each subcommand lives in its own module under :mod:`cmr_cli.commands`
and exposes ``register(app)``; modules are discovered at start-up, so a command appears
in ``cmr --help`` only once its module exists. Commands parse options, call the library
and show progress and results.

Errors: a :class:`~cmr_cli.errors.CmrError` is printed as one line ``error: ...`` and the
process exits with status 1; ``--debug`` (anywhere on the command line) prints the
traceback too. Ctrl-C prints ``interrupted`` and exits with 130.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
import traceback

import typer

try:  # newer typer vendors its own click; usage errors come from that copy
    from typer._click.exceptions import ClickException as _ClickException
except ImportError:  # pragma: no cover - older typer uses the click package
    from click.exceptions import ClickException as _ClickException

from . import __version__
from .errors import CmrError
from .help_format import tidy_help
from .ui import err_console, styled

app = typer.Typer(
    name="cmr",
    help="Learn category-specific textured 3D mesh reconstruction from annotated image collections "
         "(Kanazawa et al., ECCV 2018), on CPU or CUDA.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool):
    if value:
        typer.echo(f"cmr {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
    debug: bool = typer.Option(False, "--debug", help="Show a traceback on errors."),
):
    """cmr: one annotated image collection in, a single-image textured-mesh predictor out."""


def _register_commands() -> None:
    from . import commands

    for mod in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if mod.name.startswith("_"):
            continue
        module = importlib.import_module(f"{commands.__name__}.{mod.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(app)


_register_commands()


_COMMAND = None


def _command():
    """The click command of :data:`app`, built once, with :func:`~cmr_cli.help_format.tidy_help`'s
    help (the form of every placeholder and default)."""
    global _COMMAND
    if _COMMAND is None:
        _COMMAND = typer.main.get_command(app)
        tidy_help(_COMMAND)
    return _COMMAND


def _debug_requested(argv: list[str]) -> bool:
    return "--debug" in argv


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``cmr`` console script. Returns (and exits with) the status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = _debug_requested(argv)
    # --debug is accepted anywhere on the line, not only before the subcommand.
    args = [a for a in argv if a != "--debug"]
    if debug:
        args = ["--debug"] + args
    code = 0
    try:
        rv = _command()(args=args, prog_name="cmr", standalone_mode=False)
        code = rv if isinstance(rv, int) else 0
        if code == 130:  # typer turns Ctrl-C into a silent exit status 130 (no command returns it)
            err_console.print(styled(("interrupted", "bold red")))
    except CmrError as e:
        if debug:
            traceback.print_exc()
        err_console.print(styled(("error:", "bold red"), f" {e}"), soft_wrap=True)
        code = 1
    except typer.Exit as e:
        code = e.exit_code
        if isinstance(e.__cause__, KeyboardInterrupt):  # the same, should typer raise it
            err_console.print(styled(("interrupted", "bold red")))
    except typer.Abort:
        err_console.print(styled(("interrupted", "bold red")))
        code = 130
    except KeyboardInterrupt:
        if debug:
            traceback.print_exc()
        err_console.print(styled(("interrupted", "bold red")))
        code = 130
    except _ClickException as e:
        e.show()
        code = e.exit_code
    except MemoryError:
        if debug:
            traceback.print_exc()
        err_console.print(styled(("error:", "bold red"), " out of memory"))
        code = 1
    except Exception as e:  # a bug, not bad input: still one line unless --debug
        if debug:
            traceback.print_exc()
        err_console.print(styled(("internal error:", "bold red"), f" {type(e).__name__}: {e} "
                                 "(run again with --debug for the traceback)"), soft_wrap=True)
        code = 1
    sys.stdout.flush()
    return code


def run() -> None:
    sys.exit(main())


if __name__ == "__main__":
    run()
