"""The ``host`` command line: one group, commands loaded on first use.

Each command lives in its own module and exposes a click command named
``command``; heavy imports (scipy, control, matplotlib) happen only when that
command runs, so ``host --help`` and ``host capture`` start fast.
"""

from __future__ import annotations

import importlib
import signal
import sys

import click

from host import __version__
from host.errors import HostError

# command name -> module that defines ``command``
COMMANDS = {
    "capture": "host.cli.capture",
    "status": "host.cli.status",
    "monitor": "host.cli.monitor",
    "identify": "host.cli.identify",
    "excite": "host.cli.excite",
    "tune": "host.cli.tune",
    "autotune": "host.cli.autotune",
    "push": "host.cli.push",
    "step": "host.cli.step",
    "flash": "host.cli.flash",
    "sim": "host.cli.sim",
    "stop": "host.cli.stop",
    "clear-faults": "host.cli.clear_faults",
    "setpoint": "host.cli.setpoint",
    "ports": "host.cli.ports",
    "backup": "host.cli.backup",
    "restore": "host.cli.restore",
    "trial": "host.cli.trial",
    "serve": "host.cli.serve",
    "dashboard": "host.cli.dashboard",
}


class LazyGroup(click.Group):
    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        module_name = COMMANDS.get(name)
        if module_name is None:
            return None
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            return _not_built(name)
        return module.command


def _not_built(name: str) -> click.Command:
    @click.command(name=name, help="(not built yet)",
                   context_settings={"ignore_unknown_options": True})
    @click.argument("args", nargs=-1, type=click.UNPROCESSED)
    def stub(args: tuple[str, ...]) -> None:
        raise HostError(f"'{name}' is not built yet in this version")

    return stub


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="host")
@click.option("--debug", is_flag=True, help="Show the full traceback on errors.")
@click.pass_context
def cli(ctx: click.Context, debug: bool) -> None:
    """Tune an e-bike hub motor's speed loop: capture, identify, tune, push, flash."""
    ctx.obj = {"debug": debug}


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; every HostError becomes ``host: message`` and exit status 1, a usage
    error ``host: message`` and exit status 2."""
    args = sys.argv[1:] if argv is None else argv
    debug = "--debug" in args
    if hasattr(signal, "SIGXFSZ"):  # past a file-size limit a write fails (EFBIG), not the process
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    try:
        # without standalone mode click returns a command's Exit status instead of raising it
        status = cli.main(args=args, prog_name="host", standalone_mode=False)
    except HostError as exc:
        if debug:
            raise
        click.echo(f"host: {exc}", err=True)
        return 1
    except click.exceptions.Abort:
        click.echo("host: interrupted", err=True)
        return 130
    except click.exceptions.NoArgsIsHelpError as exc:
        exc.show()
        return exc.exit_code
    except click.UsageError as exc:  # one line too, with click's exit status 2
        where = f" (see '{exc.ctx.command_path} --help')" if exc.ctx is not None else ""
        click.echo(f"host: {exc.format_message()}{where}", err=True)
        return exc.exit_code
    except click.ClickException as exc:
        exc.show()
        return exc.exit_code
    except click.exceptions.Exit as exc:
        return exc.exit_code
    return status if isinstance(status, int) else 0
