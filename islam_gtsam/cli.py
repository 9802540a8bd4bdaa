"""`islam-gtsam` subcommands: thin wrappers over the library.

Errors a user can cause raise `IslamError`; `main()` prints its one line and exits 1, with no
traceback. Heavy imports (torch, gtsam) happen inside the commands so `--help` is instant.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import List, Optional

import typer

from islam_gtsam.errors import IslamError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="iSLAM stereo-inertial SLAM with a GTSAM back-end.")

SetOption = typer.Option(None, "--set", "-s", help="Override a config key: --set backend.solver=isam2 (repeatable).")
ConfigOption = typer.Option(None, "--config", "-c", help="Preset (euroc, kitti, tartanair, synthetic, smoke) or YAML file.")


def parse_overrides(pairs: Optional[List[str]]) -> dict[str, str]:
    """['a.b=1', ...] -> {'a.b': '1'}; a pair without '=' is an IslamError."""
    out: dict[str, str] = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise IslamError(f"--set expects KEY=VALUE (e.g. backend.solver=isam2), got '{pair}'")
        out[key.strip()] = value.strip()
    return out


@app.callback()
def _root(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages.")) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")


@app.command("config")
def config_cmd(
    config: Optional[str] = ConfigOption,
    set_: Optional[List[str]] = SetOption,
    fields: bool = typer.Option(False, "--fields", help="List every key with its default and help."),
) -> None:
    """Print the resolved config (defaults < preset < --set) as YAML."""
    from islam_gtsam.config import field_help, load_config, to_yaml

    if fields:
        for key, default, help_text in field_help():
            typer.echo(f"{key:34s} {default:12s} {help_text}")
        return
    typer.echo(to_yaml(load_config(config, parse_overrides(set_))), nl=False)


# ---- subcommands of later issues are added below, each a thin wrapper ----


def main(argv: Optional[List[str]] = None) -> None:
    """Console entry point: runs the app, turning IslamError into one line and exit code 1."""
    try:
        app(args=argv)  # standalone mode: usage errors print click's one-line message, exit 2
    except IslamError as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        typer.echo("interrupted: outputs written so far are complete; rerun to resume", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
