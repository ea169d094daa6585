"""``bpp3d --version`` and every command's ``--help`` as a pipe shows it: exit 0, nothing wider
than 80 columns, no option name cut, and an example command line at the end."""

import os
import shlex
import subprocess
import sys

import pytest
import typer

import bpp3d
from bpp3d.cli import app

GROUP = typer.main.get_command(app)
COMMANDS = sorted(GROUP.commands)


def bpp3d_cli(*args, cwd=None, **env):
    """``bpp3d ARGS`` in a fresh process, stdout a pipe, no terminal size in the environment
    (COLUMNS, LINES, TERMINAL_WIDTH unset) unless given."""
    e = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES", "TERMINAL_WIDTH")}
    e.update(env)
    return subprocess.run([sys.executable, "-m", "bpp3d.cli", *args], capture_output=True,
                          text=True, env=e, cwd=cwd, timeout=300)


def example(text: str) -> str:
    """The command line of the help's example: its last paragraph, ``Example: bpp3d ...``."""
    last = text.strip().split("\n\n")[-1].strip()
    assert last.startswith("Example: bpp3d "), last
    return last.splitlines()[0].removeprefix("Example: ")


def test_version():
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version("bpp3d")
    except PackageNotFoundError:
        v = bpp3d.__version__
    p = bpp3d_cli("--version")
    assert p.returncode == 0, p.stderr
    assert p.stdout == f"bpp3d {v}\n" and p.stderr == ""


@pytest.mark.parametrize("command", [None, *COMMANDS])
def test_help_fits_80_columns_and_ends_with_an_example(command):
    args = [command] if command else []
    p = bpp3d_cli(*args, "--help")
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert lines[0].startswith("Usage: ")
    wide = [ln for ln in lines if len(ln) > 80]
    assert not wide, "\n".join(wide)
    assert "…" not in p.stdout and "..." not in p.stdout.replace("[ARGS]...", "")
    cmd = example(p.stdout)
    assert cmd.startswith(f"bpp3d {command} " if command else "bpp3d ")
    sub = GROUP.commands[command] if command else GROUP
    for param in sub.params:  # every option and argument by its whole name
        for name in [*param.opts, *param.secondary_opts]:
            assert name in p.stdout if name.startswith("-") else param.name in p.stdout


def test_help_stays_within_80_columns_on_a_wide_terminal():
    p = bpp3d_cli("evaluate", "--help", COLUMNS="200")
    assert p.returncode == 0 and max(map(len, p.stdout.splitlines())) <= 80


def test_bare_bpp3d_shows_the_help():
    p = bpp3d_cli()
    assert p.returncode == 2 and p.stdout.startswith("Usage: ") and "evaluate" in p.stdout


@pytest.mark.parametrize("command", ["generate", "evaluate"])
def test_the_examples_run(command, tmp_path):
    """The cheap ones (the others are tried by hand: they train, serve, or simulate)."""
    cmd = shlex.split(example(bpp3d_cli(command, "--help").stdout))
    p = bpp3d_cli(*cmd[1:], cwd=tmp_path)
    assert p.returncode == 0, p.stderr
