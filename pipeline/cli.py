"""The ``nicepipe`` command line: a click group whose commands are imported only when run.

Each command lives in ``pipeline/commands/<name>.py`` and is listed in :data:`COMMANDS`; it
parses its arguments, calls one library function and writes outputs. Errors that a user can fix
are :class:`nicepipe.errors.NicepipeError`: one line on stderr, exit status 1, a traceback only
with ``-v``.
"""

from __future__ import annotations

import importlib
import logging
import os
import sys
import traceback
from pathlib import Path

import click

from nicepipe.errors import NicepipeError

# name -> "module:attribute" of a click command. Add a command here when it is built.
COMMANDS: dict[str, str] = {
    "ingest": "nicepipe.pipeline.commands.ingest:ingest",
    "synth": "nicepipe.pipeline.commands.synth:synth",
    "info": "nicepipe.pipeline.commands.info:info",
    "evaluate": "nicepipe.pipeline.commands.evaluate:evaluate",
    "cull": "nicepipe.pipeline.commands.cull:cull",
    "pretrain": "nicepipe.pipeline.commands.pretrain:pretrain",
    "decoders": "nicepipe.pipeline.commands.decoders:decoders",
    "reference": "nicepipe.pipeline.commands.reference:reference",
    "reconstruct": "nicepipe.pipeline.commands.reconstruct:reconstruct",
    "mesh": "nicepipe.pipeline.commands.mesh:mesh",
    "baseline": "nicepipe.pipeline.commands.baseline:baseline",
    "demo": "nicepipe.pipeline.commands.demo:demo",
}


class UserError(click.ClickException):
    """A :class:`NicepipeError` on its way out: one line on stderr, exit status 1."""

    exit_code = 1

    def show(self, file=None) -> None:  # noqa: ANN001 - click's signature
        click.echo(f"nicepipe: error: {self.message}", err=True)


class LazyGroup(click.Group):
    """Imports a command's module only when that command runs (fast ``--help``), and turns
    :class:`NicepipeError` into :class:`UserError` so that ``CliRunner`` sees the same exit
    status and message as the console script."""

    def invoke(self, ctx: click.Context):  # noqa: ANN201
        try:
            return super().invoke(ctx)
        except NicepipeError as exc:
            if ctx.params.get("verbose"):
                traceback.print_exc()
            raise UserError(str(exc)) from exc

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        target = COMMANDS.get(name)
        if target is None:
            return None
        module_name, attr = target.split(":")
        return getattr(importlib.import_module(module_name), attr)


class Context:
    """What every command receives through ``click.pass_obj``."""

    def __init__(self, workspace: Path, device: str, verbosity: int):
        self.workspace = workspace
        self.device = device
        self.verbosity = verbosity

    @property
    def quiet(self) -> bool:
        return self.verbosity < 0


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.option(
    "--workspace",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Output folder (default: $NICEPIPE_WORKSPACE, else ./nicepipe_work).",
)
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True)
@click.option("-v", "--verbose", count=True, help="More output; tracebacks on errors.")
@click.option("-q", "--quiet", is_flag=True, help="No progress bars, only results and errors.")
@click.version_option(package_name="nicepipe")
@click.pass_context
def cli(ctx: click.Context, workspace: Path | None, device: str, verbose: int, quiet: bool) -> None:
    """nicepipe: NICE-SLAM as a staged, deterministic batch pipeline."""
    from nicepipe.pipeline.workspace import resolve_workspace
    from nicepipe.progress import set_quiet

    set_quiet(quiet)
    verbosity = -1 if quiet else verbose
    logging.basicConfig(
        level=logging.DEBUG if verbose > 1 else logging.INFO if verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise NicepipeError("--device cuda: no CUDA device is available to torch on this machine")
    ctx.obj = Context(resolve_workspace(workspace), device, verbosity)


def main(argv: list[str] | None = None) -> None:
    """Console entry point: runs the group and turns errors into one line."""
    args = sys.argv[1:] if argv is None else argv
    verbose = any(a in ("-v", "--verbose") or (a.startswith("-v") and set(a[1:]) == {"v"}) for a in args)
    try:
        cli.main(args=args, prog_name="nicepipe", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("nicepipe: interrupted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except NicepipeError as exc:  # raised before a command ran (e.g. in option callbacks)
        if verbose:
            traceback.print_exc()
        click.echo(f"nicepipe: error: {exc}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        click.echo("nicepipe: interrupted", err=True)
        sys.exit(130)
    except Exception as exc:  # a bug, or an unexpected library failure
        if verbose or os.environ.get("NICEPIPE_DEBUG"):
            traceback.print_exc()
        click.echo(f"nicepipe: error: {type(exc).__name__}: {exc} (run with -v for a traceback)", err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
