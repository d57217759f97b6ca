"""The ``tcpcal`` command line. Exit codes follow the capture-format spec's table."""

from __future__ import annotations

import json
import os
import sys

import click

from app.capture import read_capture
from app.errors import InputError, QualityError, TcpcalError
from app.quality import Gates, all_passed, check_result
from app.report import print_solve
from app.solvers import DEFAULT_METHOD, SOLVERS, get_solver
from app.solvers.observations import observations_from_capture

EXIT_INTERRUPTED = 130


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="tcpcal")
def cli() -> None:
    """Automatic tool-centre-point calibration by ultrasonic ranging."""


@cli.command()
@click.argument("capture_file", type=click.Path(dir_okay=False))
@click.option("--method", type=click.Choice(list(SOLVERS)), default=DEFAULT_METHOD, show_default=True,
              help="bundle: joint estimate with rig pose, speed of sound and latencies; paper: the seed method.")
@click.option("--json", "as_json", is_flag=True, help="Print the spec's solve output as JSON.")
@click.option("--max-sigma-mm", type=float, default=Gates.max_sigma_mm, show_default=True,
              help="Quality gate on the largest 1-σ TCP component.")
@click.option("--max-residual-rms-s", type=float, default=Gates.max_residual_rms_s, show_default=True,
              help="Quality gate on the RMS time-of-flight residual.")
def solve(capture_file: str, method: str, as_json: bool, max_sigma_mm: float, max_residual_rms_s: float) -> None:
    """Solve a capture file for the TCP (no robot needed)."""
    capture = read_capture(capture_file)
    try:
        result = get_solver(method)(observations_from_capture(capture))
    except InputError as exc:  # the solver cannot use this rig: name the file too
        raise InputError(f"{capture_file}: {exc}") from None
    gates = Gates(max_sigma_mm=max_sigma_mm, max_residual_rms_s=max_residual_rms_s)
    checks = check_result(result, gates, len(capture.samples))
    if as_json:
        click.echo(json.dumps(result.to_json(), indent=2))
    else:
        print_solve(result, checks)
    if not all_passed(checks):
        failed = ", ".join(f"{c.name} {c.value:.3g} > {c.limit:.3g}" for c in checks if not c.passed)
        raise QualityError(f"{capture_file}: solved, but the result failed its quality checks: {failed}")


def main(argv: list[str] | None = None) -> None:
    """Entry point: one line on stderr and the documented exit code for every known failure."""
    try:
        cli.main(args=argv, prog_name="tcpcal", standalone_mode=False)
    except TcpcalError as exc:
        click.echo(f"tcpcal: {exc}", err=True)
        sys.exit(exc.exit_code)
    except click.exceptions.Abort:
        click.echo("tcpcal: interrupted", err=True)
        sys.exit(EXIT_INTERRUPTED)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except Exception as exc:  # a bug, not bad input: still one line unless asked for the traceback
        if os.environ.get("TCPCAL_DEBUG"):
            raise
        click.echo(f"tcpcal: internal error: {type(exc).__name__}: {exc} (set TCPCAL_DEBUG=1 for details)",
                   err=True)
        sys.exit(1)


if __name__ == "__main__":
    main()
