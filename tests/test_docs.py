"""The README and the docs/ pages stay true to the code.

* ``docs/reference.md`` is exactly what ``python scripts/make_reference.py`` writes.
* Every command in a shell code block (```` ```bash ````, ```` ```sh ````, ```` ```shell ````) of README.md
  and docs/*.md is checked against the code: a ``pldpo ...`` line (also ``... -m pldpo.cli ...`` after a
  launcher) is parsed by the real parser of its subcommand (``pldpo.cli.SUBCOMMANDS``, the command
  module's ``add_arguments``, ``parse_args_with_overrides`` as the CLI parses it) and its dotted
  ``KEY=VALUE`` overrides are loaded into the command's config class (``load_config``, the function
  the commands use) over the config file it names when that file is in the repository, else over
  the defaults; a ``make TARGET`` must be a Makefile target; a ``python scripts/X.py`` or
  ``python benchmarks/X.py`` must exist. So a renamed flag, knob, target or script fails here.
* Measured figures have one home. A *figure* is a number with a unit of time, ratio, share, memory,
  speed or length (``12 min 3 s``, ``110.8 s``, ``25.2 ms``, ``0.36 µs``, ``1.57×``, ``8.9 %``,
  ``592 MiB``, ``9.41 rankings/s``, ``0.34 m``; ``FIGURE`` below) not preceded by a comparison sign
  (``< 15 min`` and ``≥ 90 %`` are targets, not measurements). Two rules:

  1. README.md writes a figure only as the text of a link to a docs page's heading
     (``[1.57×](docs/results.md#benchmarks)``), and every README link whose text holds a digit
     quotes its target: that text stands under the linked heading. So the README holds no figure
     of its own, and its quotes cannot go stale.
  2. Among the docs pages (docs/reference.md aside: it is generated from code comments), a figure
     written with a decimal point and at least two significant digits (``1.57×``, ``0.34 m``, not
     the setting ``0.5 s``), or as minutes and seconds, stands in one page only; the other pages
     link to it. ``SAME_VALUE`` lists the few figures where two different measurements happen to
     share a value.
"""

from __future__ import annotations

import ast
import importlib.util
import inspect
import re
import shlex
import textwrap
from pathlib import Path

import pytest

from pldpo import cli
from pldpo_core.config import load_config, override_args, parse_args_with_overrides

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
PAGES = [README, *DOCS]


def _load_reference_script():
    spec = importlib.util.spec_from_file_location("make_reference", ROOT / "scripts" / "make_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


make_reference = _load_reference_script()


# --------------------------------------------------------------------------- #
# docs/reference.md
# --------------------------------------------------------------------------- #
def test_reference_is_generated():
    current = make_reference.OUT.read_text(encoding="utf-8") if make_reference.OUT.is_file() else ""
    assert current == make_reference.render(), f"docs/reference.md is out of date: run {make_reference.REGENERATE}"


def test_every_config_class_of_a_command_is_listed():
    """Each command that takes KEY=VALUE overrides has its config class in the script's one list."""
    for name in cli.SUBCOMMANDS:
        parser = make_reference.command_parser(name)
        parsers = {name: parser} | {f"{name} {m}": p for m, p in make_reference.subparsers(parser).items()}
        for command, p in parsers.items():
            takes_overrides = p.get_default("overrides") is not None  # add_override_arguments: default []
            assert not takes_overrides or make_reference.command_config(command) is not None, (
                f"pldpo {command} takes KEY=VALUE overrides but CONFIG_CLASSES in scripts/make_reference.py "
                "does not name its config class")


def test_schema_table_matches_the_dataset_features():
    """The column table of data_gen.schema.dataset_io's docstring (shown in docs/reference.md) lists exactly
    the columns of its ``features()``, read from that function's source (importing ``datasets`` takes
    seconds)."""
    from data_gen.schema import dataset_io

    table = dataset_io.__doc__.split("column              type")[1]
    documented = re.findall(r"^([a-z_]+)\s{2,}\S", table, flags=re.M)
    tree = ast.parse(textwrap.dedent(inspect.getsource(dataset_io.features)))
    (columns,) = [node for node in ast.walk(tree) if isinstance(node, ast.Dict)]
    assert documented == [key.value for key in columns.keys]


# --------------------------------------------------------------------------- #
# commands in shell code blocks
# --------------------------------------------------------------------------- #
FENCE = re.compile(r"^```(bash|sh|shell)\s*\n(.*?)^```", re.M | re.S)


def shell_commands(text: str) -> list[list[str]]:
    """The commands of the shell code blocks of a Markdown text, as argument lists: continuation lines
    joined, comments dropped, split at ``&&``, ``;`` and ``|``."""
    out = []
    for match in FENCE.finditer(text):
        block = re.sub(r"\\\n", " ", match.group(2))
        for line in block.splitlines():
            tokens = shlex.split(line, comments=True)
            command: list[str] = []
            for token in [*tokens, ";"]:
                if token in ("&&", ";", "|", "||"):
                    if command:
                        out.append(command)
                    command = []
                else:
                    command.append(token.rstrip(";"))
    return out


def pldpo_args(command: list[str]) -> list[str] | None:
    """The arguments after ``pldpo`` (or after ``-m pldpo.cli``) of a command, else None."""
    if command[0] == "pldpo":
        return command[1:]
    for i in range(len(command) - 1):
        if command[i] == "-m" and command[i + 1] == "pldpo.cli":
            return command[i + 2:]
    return None


def check_pldpo(argv: list[str]) -> None:
    """Parse ``pldpo ARGV`` as the CLI does and load its overrides into its config class."""
    assert argv and argv[0] in cli.SUBCOMMANDS, f"unknown subcommand in pldpo {' '.join(argv)}"
    name = argv[0]
    parser = make_reference.command_parser(name)

    def fail(message):
        raise AssertionError(message)

    for p in [parser, *make_reference.subparsers(parser).values()]:
        p.error = fail  # argparse would exit; report instead
    args = parse_args_with_overrides(parser, argv[1:])
    command = f"{name} {args.mode}" if getattr(args, "mode", None) else name
    config = make_reference.command_config(command)
    if config is None:
        return
    cls, file_option = config
    path = getattr(args, file_option, None) if file_option else None
    file = ROOT / path if path else None
    file = file / "config.yaml" if file is not None and file.is_dir() else file
    load_config(cls, file if file is not None and file.is_file() else None, override_args(args, f"pldpo {command}"))


def makefile_targets() -> set[str]:
    text = (ROOT / "Makefile").read_text(encoding="utf-8")
    return set(re.findall(r"^([A-Za-z][\w-]*)\s*:(?!=)", text, flags=re.M))


def all_commands() -> list[tuple[str, list[str]]]:
    return [(page.relative_to(ROOT).as_posix(), c) for page in PAGES
            for c in shell_commands(page.read_text(encoding="utf-8"))]


def _command_id(item):
    return f"{item[0]}: {' '.join(item[1])[:80]}"


@pytest.mark.parametrize("item", all_commands(), ids=_command_id)
def test_documented_command(item):
    page, command = item
    where = f"{page}: {' '.join(command)}"
    argv = pldpo_args(command)
    if argv is not None:
        try:
            check_pldpo(argv)
        except AssertionError as exc:
            raise AssertionError(f"{where}: {exc}") from None
        except Exception as exc:  # a ConfigError: an unknown or ill-typed knob
            raise AssertionError(f"{where}: {exc}") from None
    elif command[0] == "make":
        missing = [t for t in command[1:] if "=" not in t and not t.startswith("-") and t not in makefile_targets()]
        assert not missing, f"{where}: no Makefile target {missing}"
    elif command[0] in ("python", "python3") and len(command) > 1 and command[1].endswith(".py"):
        assert (ROOT / command[1]).is_file() or command[1].startswith("$"), f"{where}: no file {command[1]}"


def test_readme_commands_are_found():
    """The extraction sees the README's user jobs (an empty list would pass every check above)."""
    found = {pldpo_args(c)[0] for page, c in all_commands() if page == "README.md" and pldpo_args(c)}
    assert {"generate", "train", "evaluate", "experiment"} <= found


def test_a_renamed_flag_or_knob_fails():
    with pytest.raises(AssertionError):
        check_pldpo(["generate", "--config", "configs/data/town01.yaml", "--samples", "5", "--out", "x"])
    with pytest.raises(Exception, match="not a known field"):
        check_pldpo(["train", "--config", "configs/train/tiny_cpu.yaml", "train.max_step=5"])
    with pytest.raises(Exception, match="not a known field"):
        check_pldpo(["evaluate", "closed-loop", "--out", "x", "blocked_time=20"])
    check_pldpo(["evaluate", "closed-loop", "--out", "x", "blocked_time_s=20"])


# --------------------------------------------------------------------------- #
# one home per measured figure
# --------------------------------------------------------------------------- #
FIGURE = re.compile(r"(?<![\w.])\d[\d,]*(?:\.\d+)?\s?(?:min\s\d+\s?s\b|min\b|ms\b|µs\b|s\b|×|%|MiB\b|GiB\b"
                    r"|samples/s|rankings/s|tokens/s|m/s\b|m\b)")
LINK = re.compile(r"\[((?:[^\[\]]|\[[^\[\]]*\])*)\]\(([^)\s]+)\)")
#: figure -> why it stands in two pages: two different measurements with the same value
SAME_VALUE = {
    "94.8 %": "the base policy's route completion (experiment.md) and a label check (results.md)",
    "0.40 m": "PL-DPO-NLL's median shift from SFT (experiment.md) and the text probe's ADE (results.md)",
    "2.88×": "the token-count limit of packing on SmolLM2 (real_checkpoint.md) and on the 5.9 M Llama (results.md)",
}


def figures(text: str) -> list[re.Match]:
    """The FIGURE matches of a text that are measurements (not after a comparison sign)."""
    return [m for m in FIGURE.finditer(text) if text[max(0, m.start() - 2):m.start()].strip()[-1:] not in "<>≤≥"]


def anchor(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def section(page: Path, name: str) -> str:
    """The text under the heading of ``page`` whose anchor is ``name``, up to the next heading of its level
    or above ("" when there is none)."""
    lines = page.read_text(encoding="utf-8").splitlines()
    fenced, start, level = False, None, 0
    for i, line in enumerate(lines):
        fenced ^= line.lstrip().startswith("```")
        heading = re.match(r"^(#+)\s+(.*)$", line) if not fenced else None
        if heading and start is not None and len(heading.group(1)) <= level:
            return "\n".join(lines[start:i])
        if heading and start is None and anchor(heading.group(2)) == name:
            start, level = i, len(heading.group(1))
    return "\n".join(lines[start:]) if start is not None else ""


def plain(text: str) -> str:
    """Text as read: bold markers dropped, white space collapsed."""
    return " ".join(text.replace("**", "").split())


def readme_problems(text: str) -> list[str]:
    """Rule 1 of the module docstring, on the README's text."""
    problems = []
    links = list(LINK.finditer(text))
    inside = [(m.start(1), m.end(1)) for m in links]
    for fig in figures(text):
        if not any(a <= fig.start() and fig.end() <= b for a, b in inside):
            problems.append(f"README.md: the figure {fig.group()!r} is not a link to its home in docs/")
    for link in links:
        label, target = link.group(1), link.group(2)
        if not re.search(r"\d", label):
            continue
        page, _, name = target.partition("#")
        if not (page.startswith("docs/") and name):
            problems.append(f"README.md: [{label}]({target}) must link to a docs page's heading (docs/PAGE.md#heading)")
        elif not (ROOT / page).is_file() or plain(label) not in plain(section(ROOT / page, name)):
            problems.append(f"README.md: [{label}]({target}): {label!r} is not written under that heading of {page}")
    return problems


def docs_problems(pages: list[Path]) -> list[str]:
    """Rule 2 of the module docstring, on the given docs pages."""
    where: dict[str, set[str]] = {}
    for page in pages:
        for fig in figures(page.read_text(encoding="utf-8")):
            text = " ".join(fig.group().split())
            digits = re.match(r"[\d,.]+", text).group().replace(",", "").replace(".", "").lstrip("0")
            if ("." in text and len(digits) >= 2) or re.search(r"min \d", text):
                where.setdefault(text, set()).add(page.name)
    return [f"the figure {fig!r} is written in {', '.join(sorted(names))}: keep it in one page and link to it there"
            for fig, names in sorted(where.items()) if len(names) > 1 and fig not in SAME_VALUE]


def test_readme_figures_are_links_to_their_home():
    assert readme_problems(README.read_text(encoding="utf-8")) == []


def test_docs_figures_have_one_home():
    assert docs_problems([p for p in DOCS if p.name != "reference.md"]) == []


def test_the_figure_rules_fail_on_a_copy(tmp_path):
    """A figure copied into the README, a stale quote, or a figure copied into a second page is caught."""
    readme = README.read_text(encoding="utf-8")
    assert readme_problems(readme + "\nThe demo took 13 min 42 s.\n")
    assert readme_problems(readme + "\n[9.99×](docs/results.md#benchmarks)\n")
    assert readme_problems(readme + "\n[2.72×](docs/results.md#no-such-heading)\n")
    copy = tmp_path / "copy.md"
    copy.write_text("The greedy decoder is 1.57× faster.\n", encoding="utf-8")
    assert docs_problems([ROOT / "docs" / "results.md", copy])
    assert not docs_problems([copy])


def test_links_resolve():
    """Every relative link and picture of README.md and docs/*.md names a file that exists, and a
    ``#heading`` a heading of that page."""
    problems = []
    for page in PAGES:
        for link in LINK.finditer(page.read_text(encoding="utf-8")):
            target = link.group(2)
            if re.match(r"^[a-z]+:", target):
                continue  # http(s), mailto
            path, _, name = target.partition("#")
            file = (page.parent / path).resolve() if path else page
            if not file.exists():
                problems.append(f"{page.relative_to(ROOT)}: {target}: no such file")
            elif name and file.suffix == ".md" and not section(file, name):
                problems.append(f"{page.relative_to(ROOT)}: {target}: no such heading")
    assert problems == []
