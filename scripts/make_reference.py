"""Write docs/reference.md from the code, so the reference cannot drift from it.

    python scripts/make_reference.py            # rewrite docs/reference.md
    python scripts/make_reference.py --check    # exit 1 when docs/reference.md is out of date

Three parts, each read from the code:

* **Commands**: every subcommand of ``pldpo.cli.SUBCOMMANDS``, its ``add_arguments`` on an
  argparse parser built as ``pldpo.cli`` builds it, shown as its ``--help`` usage and options.
* **Scripts**: the first docstring paragraph of every ``scripts/*.py`` and ``benchmarks/*.py``.
* **Config knobs**: every config dataclass in ``CONFIG_CLASSES`` below, walked field by field
  (nested dataclasses as dotted keys), with the type, the default and the ``# ...`` comment lines
  written above the field in its source.
* **Dataset schema**: the column table of ``data_gen.schema.dataset_io``, the scene JSON of
  ``data_gen.schema.scene`` and the action text of ``data_gen.schema.actions`` (their docstrings).

``tests/test_docs.py`` fails when docs/reference.md differs from what this script writes.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import importlib
import inspect
import os
import sys
import textwrap
import types
import typing
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as `python scripts/make_reference.py` from a checkout
    sys.path.insert(0, str(ROOT))

from pldpo import cli  # noqa: E402

OUT = ROOT / "docs" / "reference.md"
REGENERATE = "python scripts/make_reference.py"

#: Every config dataclass a config file or a command reads (``load_config``): the one list to update
#: when a config class moves. Each entry: ``module:Class``, the config files it reads (globs from the
#: repository root), the commands whose ``KEY=VALUE`` overrides it takes and, for each such command,
#: the option naming its config file (a folder means its ``config.yaml``; None: no file, defaults).
CONFIG_CLASSES: list[dict] = [
    {"cls": "data_gen.generation.generation_config:GenerateConfig", "files": ["configs/data/*.yaml"],
     "commands": {"generate": "config", "collect": "config"}},
    {"cls": "pldpo.collection.config:CollectConfig", "files": [], "commands": {}},
    {"cls": "pldpo.training.config:RunConfig", "files": ["configs/train/*.yaml"],
     "commands": {"train": "config", "evaluate offline": "run"}},
    {"cls": "pldpo.evaluation.closed_loop:EvalSuite", "files": ["configs/eval/*.yaml"],
     "commands": {"evaluate closed-loop": "suite"}},
    {"cls": "pldpo.pipelines.demo:DemoConfig", "files": [], "commands": {"demo": None}},
    {"cls": "pldpo.pipelines.experiment_config:ExperimentConfig", "files": ["configs/experiments/miniature.yaml"],
     "commands": {"experiment": "config"}},
    {"cls": "pldpo.pipelines.on_policy_config:OnPolicyConfig", "files": ["configs/experiments/on_policy.yaml"],
     "commands": {"iterate": "config"}},
    {"cls": "data_gen.carla_bridge.lmdrive_import:LMDriveImportConfig", "files": [],
     "commands": {"import-lmdrive": "config"}},
    {"cls": "pldpo.carla_agent:CarlaAgentConfig", "files": [], "commands": {"serve": "config"}},
]

#: Folders of the scripts listed with their docstrings' first paragraph (read from the source, not imported).
SCRIPT_DIRS = ["scripts", "benchmarks"]

#: Where the dataset schema is documented (module docstrings), in the order shown.
SCHEMA_MODULES = ["data_gen.schema.dataset_io", "data_gen.schema.scene", "data_gen.schema.actions"]

HELP_WIDTH = "100"  # argparse reads COLUMNS: a fixed width keeps the output the same on every terminal

INTRO = """\
# Reference: commands, config knobs, dataset schema

Generated from the code by `{regenerate}`; do not edit by hand (`tests/test_docs.py` fails
when this page differs from what the script writes). The [README](../README.md) has the user jobs.

- [Commands](#commands)
- [Scripts](#scripts)
- [Config knobs](#config-knobs)
- [Dataset schema](#dataset-schema)
"""

CONFIG_INTRO = """\
## Config knobs

Configs are typed dataclasses mirrored by YAML files. Any field can be overridden on the command
line as a dotted `KEY=VALUE` pair after the options (`train.max_steps=50`,
`loss.beta_by_scene.turn=0.40`, `lora.target_modules=[q_proj,v_proj]`; values are read as YAML).
Every problem is reported at once with its field path (`loss.beta_by_scene.turn must be > 0, got
-1.0`), and every run saves its resolved config beside its outputs. The defaults below are the
dataclasses' own; a config file sets some of them differently. `configs/` links to the configs
shipped inside the package (`pldpo/configs/`); `configs/accelerate/*.yaml` are `accelerate launch`
configs ({accelerate}).
"""


# --------------------------------------------------------------------------- #
# the config classes
# --------------------------------------------------------------------------- #
def config_class(entry: dict) -> type:
    """The dataclass an entry of ``CONFIG_CLASSES`` names (``module:Class``)."""
    module, _, name = entry["cls"].partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise ImportError(f"{entry['cls']} ({exc}): update CONFIG_CLASSES at the top of {Path(__file__).name}") from exc


def command_config(command: str) -> tuple[type, str | None] | None:
    """(config class, option naming its file) of a command (``"train"``, ``"evaluate offline"``), or None."""
    for entry in CONFIG_CLASSES:
        if command in entry["commands"]:
            return config_class(entry), entry["commands"][command]
    return None


def field_comments(cls: type) -> dict[str, str]:
    """The ``# ...`` comment lines written above each field of ``cls`` (and of the dataclasses it derives
    from), joined; a field right below another one of the same type without a comment of its own shares
    that one's (``turn_kp`` / ``turn_ki`` / ``turn_kd``)."""
    out: dict[str, str] = {}
    for klass in reversed([k for k in cls.__mro__ if dataclasses.is_dataclass(k)]):
        lines, _ = inspect.getsourcelines(klass)
        body = ast.parse(textwrap.dedent("".join(lines))).body[0]
        previous: tuple[str, int, str] | None = None  # (comment, last line, type) of the field above
        for node in body.body:
            if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
                continue
            row, comment = node.lineno - 1, []
            while row >= 1 and lines[row - 1].strip().startswith("#"):
                row -= 1
                comment.insert(0, lines[row].strip().lstrip("#").strip())
            text = " ".join(comment)
            annotation = ast.unparse(node.annotation)
            if not text and previous is not None and previous[1:] == (node.lineno - 1, annotation):
                text = previous[0]
            out[node.target.id] = text
            previous = (text, node.end_lineno or node.lineno, annotation)
    return out


def type_name(tp: typing.Any) -> str:
    """A field type as a reader writes it: ``int | None``, ``list[str]``, ``a | b`` for a Literal."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Literal:
        return " | ".join(str(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        return " | ".join("None" if a is type(None) else type_name(a) for a in args)
    if origin is not None:
        return f"{getattr(origin, '__name__', str(origin))}[{', '.join(type_name(a) for a in args)}]"
    return getattr(tp, "__name__", str(tp).replace("typing.", ""))


def default_text(value: typing.Any) -> str:
    """A default as it is written in YAML or on the command line (flow style)."""
    if value is None:
        return "null"
    text = yaml.safe_dump(value, default_flow_style=True, sort_keys=False, width=10_000).strip()
    return text.removesuffix("\n...").removesuffix("...").strip()


def field_rows(obj: typing.Any, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """(dotted key, type, default, comment) of every field of the config dataclass instance ``obj`` (its
    defaults); a nested dataclass, also the items of a list of them (``key[].field``), is walked into
    with the values its parent gives it, after a row of its own when its field has a comment."""
    cls = type(obj)
    hints, comments = typing.get_type_hints(cls), field_comments(cls)
    rows = []
    for f in dataclasses.fields(cls):
        tp, key, value, comment = hints[f.name], prefix + f.name, getattr(obj, f.name), comments.get(f.name, "")
        (item,) = typing.get_args(tp) if typing.get_origin(tp) is list else (None,)
        if dataclasses.is_dataclass(value):
            if comment:
                rows.append((key, type(value).__name__, "", comment))
            rows += field_rows(value, key + ".")
        elif item is not None and dataclasses.is_dataclass(item):
            rows.append((key, f"list[{item.__name__}]", default_text([dataclasses.asdict(v) for v in value]), comment))
            rows += field_rows(item(), key + "[].")
        else:
            rows.append((key, type_name(tp), default_text(value), comment))
    return rows


def cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def config_section(entry: dict) -> str:
    cls = config_class(entry)
    files = sorted(str(p.relative_to(ROOT)) for pattern in entry["files"] for p in ROOT.glob(pattern))
    where = [f"`{cls.__module__}.{cls.__name__}`"]
    if files:
        where.append("files: " + ", ".join(f"`{f}`" for f in files))
    if entry["commands"]:
        where.append("overrides of " + ", ".join(f"`pldpo {c}`" for c in entry["commands"]))
    doc = inspect.getdoc(cls) or ""
    if doc.startswith(f"{cls.__name__}("):  # the dataclass's generated signature, not a docstring
        doc = ""
    out = [f"### {cls.__name__}", "", "; ".join(where) + ".", ""]
    if doc:
        out += [doc, ""]
    out += ["| key | type | default | meaning |", "|---|---|---|---|"]
    out += [f"| `{key}` | {cell(tp)} | {f'`{cell(default)}`' if default else ''} | {cell(comment)} |"
            for key, tp, default, comment in field_rows(cls())]
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------- #
# the commands
# --------------------------------------------------------------------------- #
class HelpWithDefaults(argparse.RawDescriptionHelpFormatter):
    """``--help`` as ``pldpo.cli`` prints it, with an option's default added where it has one (not None,
    false or empty) that its help does not already name."""

    def _get_help_string(self, action: argparse.Action) -> str | None:  # argparse's hook for the help text
        text = action.help or ""
        default = action.default
        empty = default is None or default is False or default == "" or default == [] or default == argparse.SUPPRESS
        if empty or "default" in text or not action.option_strings:
            return action.help
        return f"{text} (default: %(default)s)".strip()


def command_parser(name: str, formatter: type = argparse.RawDescriptionHelpFormatter) -> argparse.ArgumentParser:
    """The parser of ``pldpo NAME`` as ``pldpo.cli.main`` builds it (the module's ``add_arguments``)."""
    module_name, help_text = cli.SUBCOMMANDS[name]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"pldpo {name}", description=help_text, formatter_class=formatter)
    module.add_arguments(parser)
    return parser


def subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The sub-subcommands of a parser (``evaluate offline`` / ``closed-loop``); argparse keeps them in
    ``_actions`` only (there is no public accessor)."""
    for action in parser._actions:
        if isinstance(getattr(action, "choices", None), dict):
            return dict(action.choices)
    return {}


def command_section(name: str) -> str:
    parser = command_parser(name, HelpWithDefaults)
    out = [f"### pldpo {name}", "", cli.SUBCOMMANDS[name][1] + ".", ""]
    parsers = [(f"pldpo {name}", parser)] + [(f"pldpo {name} {mode}", sub) for mode, sub in subparsers(parser).items()]
    for title, p in parsers:
        if title != f"pldpo {name}":
            out += [f"#### {title}", ""]
        config = command_config(title.removeprefix("pldpo "))
        if config is not None:
            out += [f"`KEY=VALUE` overrides: fields of [`{config[0].__name__}`](#{config[0].__name__.lower()}).", ""]
        p.formatter_class = HelpWithDefaults
        if p is parser:
            p.description = None  # the one-line help stands above
        help_text = p.format_help().replace(str(ROOT) + os.sep, "").replace(str(ROOT), ".")  # no machine paths
        out += ["```text", help_text.rstrip(), "```", ""]
    return "\n".join(out)


def scripts_section() -> str:
    out = ["## Scripts", "", "The first paragraph of each one's docstring (the scripts that take options print them with `--help`):", ""]
    for folder in SCRIPT_DIRS:
        out += [f"| `{folder}/` | what it does |", "|---|---|"]
        for path in sorted((ROOT / folder).glob("*.py")):
            doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or ""
            first = " ".join(doc.split("\n\n")[0].split())
            out.append(f"| `{path.name}` | {cell(first)} |")
        out.append("")
    return "\n".join(out)


# --------------------------------------------------------------------------- #
# the dataset schema
# --------------------------------------------------------------------------- #
def schema_section() -> str:
    out = ["## Dataset schema", "",
           "From the docstrings of " + ", ".join(f"`{m}`" for m in SCHEMA_MODULES) + ".", ""]
    for name in SCHEMA_MODULES:
        doc = inspect.getdoc(importlib.import_module(name)) or ""
        out += [f"### `{name}`", "", "```text", doc.rstrip(), "```", ""]
    out += ["Optional column `visual_features` (`pldpo.training.vision.FEATURES_COLUMN`): Array2D (L, F) float16, or L lists of F numbers per row, "
            "precomputed visual tokens read only with `model.vision=features` ([vision.md](vision.md)).", ""]
    return "\n".join(out)


def render() -> str:
    """The whole of docs/reference.md."""
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = HELP_WIDTH
    try:
        commands = [command_section(name) for name in cli.SUBCOMMANDS]
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old
    accelerate = ", ".join(f"`{p.name}`" for p in sorted((ROOT / "configs" / "accelerate").glob("*.yaml")))
    parts = [INTRO.format(regenerate=REGENERATE), "## Commands\n",
             "Each block is the subcommand's `--help`, with the defaults added. Errors in a config, a file or a row are one line "
             "naming the file, field or value, with exit code 2 (`PLDPO_DEBUG=1` shows the traceback; "
             "[bad_inputs.md](bad_inputs.md) lists the bad inputs tried). Every command that reads a config "
             "takes its overrides the same way, as dotted `KEY=VALUE` pairs after the options; the older "
             "`--set KEY=VALUE` still works and prints a deprecation message.\n",
             *commands, scripts_section(), CONFIG_INTRO.format(accelerate=accelerate),
             *(config_section(entry) for entry in CONFIG_CLASSES), schema_section()]
    return "\n".join(parts).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 when docs/reference.md is out of date")
    args = parser.parse_args(argv)
    text = render()
    if args.check:
        current = OUT.read_text(encoding="utf-8") if OUT.is_file() else ""
        if current != text:
            print(f"{OUT.relative_to(ROOT)} is out of date: run {REGENERATE}", file=sys.stderr)
            return 1
        return 0
    OUT.write_text(text, encoding="utf-8")
    print(f"wrote {OUT.relative_to(ROOT)} ({len(text.splitlines())} lines)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
