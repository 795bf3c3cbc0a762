"""``uscenes-tools`` command line. A thin shell: each command parses options, calls one
stage function and reports. Commands are imported lazily so that ``--help`` is instant and a
command's heavy dependencies (open3d, numba) load only when it runs.

Each command lives next to its stage as a ``click.Command`` object; add new ones to
``COMMANDS`` as ``name: "module:attribute"``.
"""

from __future__ import annotations

import importlib
import logging
import sys

import click

from . import __version__
from .errors import UScenesError

COMMANDS: dict[str, str] = {
    "demo": "uscenes_tools.demo:demo_command",
    "synth": "uscenes_tools.sim.synth:synth_command",
    "inspect": "uscenes_tools.rosio.inspect:inspect_command",
    "build-targets": "uscenes_tools.build:build_targets_command",
    "validate": "uscenes_tools.validate:validate_command",
    "qa": "uscenes_tools.qa.report:qa_command",
    "render": "uscenes_tools.qa.render:render_command",
    "export-mcap": "uscenes_tools.qa.export:export_mcap_command",
}

SHORT_HELP: dict[str, str] = {
    "demo": "Synthesise sample data and run the main jobs on it.",
    "synth": "Simulate raw ROV logs (RGB + 3D sonar + pose) with known truth.",
    "inspect": "Topics, types, rates, frame ids and TF tree of a log; --pipeline checks a definition.",
    "build-targets": "Build BEV occupancy targets (Zarr shards + Parquet index) for sessions.",
    "validate": "Check a built session against its schema and invariants.",
    "qa": "Write a dataset QA report (HTML + JSON) for a session.",
    "render": "Render the QA gallery picture of one frame.",
    "export-mcap": "Export a scene's targets to MCAP for Foxglove / RViz.",
}


class LazyGroup(click.Group):
    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        target = COMMANDS.get(name)
        if target is None:
            return None
        module_name, attr = target.split(":")
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.startswith("uscenes_tools"):
                return _unavailable(name, str(exc))
            raise
        return getattr(module, attr)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        # Use the static short help so that listing commands imports nothing.
        rows = [(name, SHORT_HELP.get(name, "")) for name in COMMANDS]
        with formatter.section("Commands"):
            formatter.write_dl(rows)


def _unavailable(name: str, why: str) -> click.Command:
    @click.command(name, help=f"(not available in this build: {why})")
    def cmd() -> None:
        raise click.ClickException(f"{name} is not available in this build: {why}")

    return cmd


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="uscenes-tools")
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
def cli(verbose: int) -> None:
    """Underwater RGB + 3D-sonar dataset toolkit: raw logs -> BEV occupancy targets."""
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


def main(argv: list[str] | None = None) -> None:
    """Entry point: errors of ours become one readable line and exit status 2."""
    run_cli(cli, "uscenes-tools", argv)


def run_cli(group: click.Command, prog_name: str, argv: list[str] | None = None) -> None:
    """Run a click group with the project's error contract (shared by both console scripts):
    a ``UScenesError`` is one red line and exit status 2 (or the error's ``exit_code``: 1 for
    a QA verdict FAIL), Ctrl-C is 130, usage errors are click's own message and status."""
    try:
        group.main(args=argv, prog_name=prog_name, standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("Aborted.", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except UScenesError as exc:
        click.secho(f"error: {exc}", fg="red", err=True)
        sys.exit(getattr(exc, "exit_code", 2))
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)


if __name__ == "__main__":
    main()
