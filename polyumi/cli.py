"""The `polyumi` command: one entry point, a sub-command group per part of the system.

Usage:
    polyumi firmware build | flash | sim | gen-board
    polyumi daemon run [--sim]
    polyumi gopro scan | pair | status | import
    polyumi sync --from URL --to DATA_DIR
    polyumi dataset synth --out PATH
    polyumi train --policy vista|dp --dataset PATH --out RUN_DIR
    polyumi train-classifier --dataset PATH --out DIR
    polyumi serve --checkpoint RUN_DIR [--host 127.0.0.1] [--port 8765]
    polyumi deploy (--checkpoint RUN_DIR | --policy scripted | --server URL) --robot sim|fr3 --task TASK
"""

from __future__ import annotations

import logging
import sys

import typer

from polyumi import __version__
from polyumi.daemon.cli import app as daemon_app
from polyumi.daemon.gopro.cli import app as gopro_app
from polyumi.firmware.tools.cli import app as firmware_app
from polyumi.firmware.tools.cli import fail
from polyumi.firmware.tools.sim import FirmwareToolError
from polyumi.host.deploy.cli import deploy_cmd
from polyumi.host.deploy.server import serve_cmd
from polyumi.host.ingest.gopro_import import import_cmd
from polyumi.host.sync.cli import sync_cmd
from polyumi.learning.classify_cli import train_classifier_cmd
from polyumi.learning.cli import dataset_app, train_cmd

app = typer.Typer(help="PolyUMI: vision + touch + contact-audio demonstrations, from gripper to robot.",
                  no_args_is_help=True)
app.add_typer(firmware_app, name="firmware")
app.add_typer(daemon_app, name="daemon")
app.add_typer(gopro_app, name="gopro")
# Host commands live in polyumi.host (the daemon never imports it): registered here, at the root.
gopro_app.command("import")(import_cmd)
app.command("sync")(sync_cmd)
# The learning commands import torch only when they run (the Pi has none).
app.add_typer(dataset_app, name="dataset")
app.command("train")(train_cmd)
app.command("train-classifier")(train_classifier_cmd)
# Deployment: mujoco, franky and torch load only when a command runs.
app.command("serve")(serve_cmd)
app.command("deploy")(deploy_cmd)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"polyumi {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages."),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    """Set up logging for every sub-command (to stderr, so stdout stays for results)."""
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


@firmware_app.command("sim")
def firmware_sim(
    demo: bool = typer.Option(False, "--demo", help="Run a scripted session against the simulated board and exit."),
    board_id: str = typer.Option("e6614c311b7e5a2f", "--board-id", help="16 hex digits."),
) -> None:
    """Run the real firmware on the MicroPython unix port with a simulated board.

    The first line printed is the pty to open as the MCU's serial port. Then type commands:
    `press [SECONDS]`, `short`, `long`, `led`, `hang`, `quit`.

    Usage: polyumi firmware sim            (interactive)
           polyumi firmware sim --demo     (scripted session, exits non-zero on any failure)
    """
    import signal

    from polyumi.firmware.tools.sim import SimulatedBoard, interactive

    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # unwind, so the board is powered off
    try:
        if demo:
            from polyumi.demo import run_demo

            report = run_demo(typer.echo)
            if not report.ok:
                raise typer.Exit(code=1)
            typer.echo("demo passed: the firmware and the daemon's MCU link work end to end")
            return
        with SimulatedBoard(board_id=board_id) as sim:
            typer.echo(sim.port)
            interactive(sim, sys.stdin, typer.echo)
    except FirmwareToolError as exc:
        raise fail(exc) from exc
    except KeyboardInterrupt:
        raise typer.Exit(code=0) from None  # Ctrl-C: the board was powered off on the way out
