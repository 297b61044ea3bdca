"""The ``pldpo`` command: one console script, one subcommand per user job.

Each subcommand lives in its own module of ``pldpo.commands`` exposing

    add_arguments(parser: argparse.ArgumentParser) -> None
    run(args: argparse.Namespace) -> int
    HELP: str   # optional: the command's help text when it is not the module docstring

and is imported only when invoked, so ``pldpo --help`` stays fast and
``pldpo generate`` never imports torch.

    pldpo --help
    pldpo generate --config configs/data/town01.yaml --num-samples 2000 --out runs/data

Every command that reads a config takes its overrides the same way: dotted ``KEY=VALUE``
pairs after the options (``pldpo train --config C train.max_steps=50``,
``pldpo evaluate closed-loop --suite S blocked_time_s=20``). The old ``--set KEY=VALUE``
still works and prints a deprecation message.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from pldpo import __version__
from pldpo_core.config import ConfigError, parse_args_with_overrides

#: subcommand -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "generate": ("pldpo.commands.generate", "generate a ranked Plackett-Luce preference dataset in the built-in simulator"),
    "collect": ("pldpo.commands.collect", "on-policy preference data: a policy drives routes, its own branch points ranked"),
    "narrate": ("pldpo.commands.narrate", "render a scene (or a dataset's prompts) as template / flat / csn text"),
    "data-report": ("pldpo.commands.data_report", "dataset card (report.md + PNGs, label-consistency checks) or one row drawn"),
    "build-tiny-model": ("pldpo.commands.build_tiny_model", "train a BPE tokenizer and build the small embedded Llama from a dataset"),
    "train": ("pldpo.commands.train", "LoRA training: SFT or listwise PL-DPO + NLL"),
    "policy-negatives": ("pldpo.commands.policy_negatives",
                         "add a policy's own riskier actions to a dataset as rejected candidates (rolled out in the world)"),
    "evaluate": ("pldpo.commands.evaluate", "offline ranking checks per text condition and closed-loop driving"),
    "import-checkpoint": ("pldpo.commands.import_checkpoint",
                          "dequantize a GGUF checkpoint once into a plain safetensors model folder with its tokenizer"),
    "import-lmdrive": ("pldpo.commands.import_lmdrive", "import LMDrive logs as scenes and Plackett-Luce preference samples"),
    "serve": ("pldpo.commands.serve", "CSN text and the supervised policy as a local HTTP service (for CARLA's own Python)"),
    "demo": ("pldpo.commands.demo", "the whole pipeline end to end on the embedded default (CPU, minutes)"),
    "experiment": ("pldpo.commands.experiment", "the paper's experiment in miniature: objectives, text conditions, noise"),
    "iterate": ("pldpo.commands.iterate", "on-policy rounds: collect with the policy, PL-DPO-NLL on its rankings, repeat"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pldpo",
        description="Preference alignment of driving language models with listwise Plackett-Luce DPO.",
    )
    parser.add_argument("--version", action="version", version=f"pldpo {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_module, help_text) in SUBCOMMANDS.items():
        sub.add_parser(name, help=help_text, description=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv or argv[0] not in SUBCOMMANDS:
        args = parser.parse_args(argv)  # handles --help, --version and unknown commands
        parser.print_help()
        return 0 if args.command is None and not argv else 2
    name, rest = argv[0], argv[1:]
    module_name, help_text = SUBCOMMANDS[name]
    module = importlib.import_module(module_name)
    sub = argparse.ArgumentParser(prog=f"pldpo {name}", description=(getattr(module, "HELP", None) or module.__doc__ or help_text).strip(),
                                  formatter_class=argparse.RawDescriptionHelpFormatter)
    module.add_arguments(sub)
    args = parse_args_with_overrides(sub, rest)
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # user-facing errors print one clear line, not a traceback

        if (isinstance(exc, (ConfigError, OSError, ValueError)) or disk_full(exc)) and not _debug():
            print(f"pldpo {name}: error: {error_line(exc)}", file=sys.stderr)
            return 2
        raise


#: how a failed write (a full disk) reads in the errors of writers that do not raise OSError (torch.save, safetensors)
WRITE_FAILED_MARKS = ("No space left on device", "StorageFull", "os error 28", "file write failed")


def disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` (any type) reports a failed write such as a full disk."""
    return any(mark in str(exc) for mark in WRITE_FAILED_MARKS)


def error_line(exc: BaseException) -> str:
    """The user-facing text of an error: an operating-system error as ``path: reason`` (a file
    where a folder was expected, a read-only folder, a full disk), anything else as its message."""
    if isinstance(exc, OSError) and exc.strerror and exc.errno is not None:
        where = exc.filename if exc.filename is not None else "writing output"
        also = f" -> {exc.filename2}" if getattr(exc, "filename2", None) else ""
        return f"{where}{also}: {exc.strerror}"
    if disk_full(exc) and not isinstance(exc, (OSError, ValueError)):
        first = str(exc).strip().splitlines()[0]
        return f"writing output failed ({type(exc).__name__}: {first[:200]}); is the disk full?"
    return str(exc)


def _debug() -> bool:
    import os

    return os.environ.get("PLDPO_DEBUG", "") not in ("", "0")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
