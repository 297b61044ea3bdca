"""The console script frame."""

import subprocess
import sys

from pldpo import __version__
from pldpo.cli import SUBCOMMANDS, main


def test_version_and_help(capsys):
    try:
        main(["--version"])
    except SystemExit as exc:
        assert exc.code == 0
    assert __version__ in capsys.readouterr().out
    assert main([]) == 0
    out = capsys.readouterr().out
    for name in SUBCOMMANDS:
        assert name in out


def test_every_subcommand_has_help():
    for name in SUBCOMMANDS:
        proc = subprocess.run([sys.executable, "-m", "pldpo.cli", name, "--help"], capture_output=True, text=True)
        assert proc.returncode == 0, (name, proc.stderr)
        assert "usage: pldpo " + name in proc.stdout


def test_data_gen_never_imports_torch_or_pldpo():
    """data_gen stands on pldpo_core only: no torch, nothing of pldpo."""
    code = ("import sys, importlib, pkgutil, data_gen\n"
            "for m in pkgutil.walk_packages(data_gen.__path__, 'data_gen.'):\n"
            "    if 'carla' in m.name: continue\n"
            "    importlib.import_module(m.name)\n"
            "bad = [k for k in sys.modules if k == 'torch' or k == 'pldpo' or k.startswith('pldpo.')]\n"
            "print(bad); sys.exit(1 if bad else 0)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_one_override_syntax():
    """KEY=VALUE pairs anywhere among the options; the old --set (repeated or with several values) still
    works with a deprecation message; a positional that is not KEY=VALUE is an error."""
    import argparse

    import pytest

    from pldpo_core.config import (
        ConfigError,
        add_override_arguments,
        override_args,
        parse_args_with_overrides,
    )

    parser = argparse.ArgumentParser(prog="x")
    parser.add_argument("--config")
    add_override_arguments(parser)
    args = parse_args_with_overrides(parser, ["a=1", "--config", "c.yaml", "b.c=2"])
    assert args.config == "c.yaml" and override_args(args) == ["a=1", "b.c=2"]
    args = parse_args_with_overrides(parser, ["--set", "a=1", "b=2", "--set", "c=3", "d=4"])
    assert override_args(args) == ["a=1", "b=2", "c=3", "d=4"]
    with pytest.raises(ConfigError, match="overrides look like key.sub=value"):
        override_args(parse_args_with_overrides(parser, ["oops"]))
