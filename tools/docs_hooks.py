"""mkdocs hooks (mkdocs.yml: `hooks:`) that make the site from the repository as it is, with nothing kept twice:

- README.md, the GitHub front page, is the site's home page (`index.md`), its `docs/NAME` links rewritten to
  the site's `NAME`, so `mkdocs build --strict` checks the README's links and anchors too;
- `reference/<command>.md`: one page per console script of pyproject.toml (`dpr-data`, `dpr-train`), listing
  every subcommand of the CLI module's `Command` union with each option's flag, type, default and help text,
  as tyro shows them in `--help` (the help texts are the config dataclasses' field docstrings);
- pymdownx.snippets reads from the repository root wherever mkdocs runs (`--8<-- "experts/NAME/recipe.sh"`).

Nothing here downloads anything.
"""

from __future__ import annotations

import html
import importlib
import re
import textwrap
import tomllib
import warnings
from pathlib import Path

from mkdocs.config.defaults import MkDocsConfig
from mkdocs.structure.files import File, Files

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"

# Markdown links and images whose target starts with docs/: [text](docs/NAME.md#anchor), ![alt](docs/x.png)
DOCS_LINK = re.compile(r"(\]\()docs/")


def on_config(config: MkDocsConfig) -> MkDocsConfig:
    snippets = config.mdx_configs.setdefault("pymdownx.snippets", {})
    snippets["base_path"] = [str(REPO)]
    snippets["check_paths"] = True  # a missing snippet fails the build
    return config


def on_files(files: Files, config: MkDocsConfig) -> Files:
    files.append(File.generated(config, "index.md", content=home_page(README.read_text())))
    for prog, module in console_scripts().items():
        files.append(File.generated(config, f"reference/{prog}.md", content=cli_reference(prog, module)))
    return files


def home_page(readme: str) -> str:
    """README.md as the site's index.md: its links into docs/ made relative to the site's root."""
    return DOCS_LINK.sub(r"\1", readme)


def console_scripts() -> dict[str, str]:
    """{command: module} from pyproject.toml's [project.scripts] ("dpr-data" -> "dpr_data.cli")."""
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    return {name: target.split(":")[0] for name, target in scripts.items()}


def cli_reference(prog: str, module: str) -> str:
    """The option reference of one command: every subcommand of `module.Command`, each option as tyro shows it."""
    import tyro.extras

    mod = importlib.import_module(module)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # get_parser is marked deprecated in tyro 1.0; it still builds the parser
        parser = tyro.extras.get_parser(mod.Command, prog=prog)
    doc = (mod.__doc__ or "").strip().split("\n", 1)
    lines = [f"# `{prog}` options", "",
             "Generated from the config dataclasses when the site is built (the same texts as "
             f"`{prog} SUBCOMMAND --help`).", ""]
    if doc[0]:
        lines += [_cell(doc[0]), ""]
    if len(doc) > 1 and doc[1].strip():
        lines += ["```text", _dedent(doc[1]), "```", ""]
    seen: dict[tuple, str] = {}
    for name, sub in _subparsers(parser).items():
        lines += [f"## `{prog} {name}`", ""]
        signature = tuple((tuple(a.option_strings), a.dest, a.help) for a in sub._actions)
        if sub.description:
            lines += [_cell(sub.description), ""]
        if signature in seen:  # another name for a command above (an alias): its options once
            first = seen[signature]
            lines += [f"Its options are those of [`{prog} {first}`](#{_slug(prog, first)}).", ""]
            continue
        seen[signature] = name
        groups: dict[str, list] = {}  # positionals and plain options in one table, each nested config in its own
        for group in sub._action_groups:
            title = "" if group.title in ("options", "positional arguments") else group.title
            groups.setdefault(title, []).extend(a for a in group._group_actions if a.dest != "help")
        for title, actions in groups.items():
            if not actions:
                continue
            if title:
                lines += [f"**{html.escape(title)}**", ""]
            lines += ["| option | type | default | what it does |", "| --- | --- | --- | --- |"]
            lines += [_row(a) for a in actions]
            lines.append("")
    return "\n".join(lines)


def _subparsers(parser) -> dict:
    """{name: parser} of a parser's subcommands (tyro's own subparsers action, so found by its choices)."""
    for action in parser._actions:
        if isinstance(getattr(action, "choices", None), dict):
            return action.choices
    return {}


def _row(action) -> str:
    help_text = (action.help or "").replace("%%", "%").rstrip()
    default = ""
    if help_text.endswith("(required)"):  # tyro ends each help text with "(required)" or "(default: VALUE)"
        default, help_text = "required", help_text[: -len("(required)")]
    elif help_text.endswith(")") and (at := help_text.rfind("(default: ")) >= 0:
        default, help_text = f"`{help_text[at + len('(default: '):-1]}`", help_text[:at]
    if action.option_strings:
        flag = " / ".join(f"`{s}`" for s in action.option_strings)
    else:  # a positional argument
        flag = f"`{action.dest.split('.')[-1].upper()}` (positional)"
        default = default or "required"
    kind = "flag" if action.nargs == 0 else f"`{action.metavar}`" if action.metavar else ""
    return f"| {flag} | {kind} | {default} | {_cell(help_text)} |"  # a | inside `code` is no column break


def _cell(text: str) -> str:
    """Help text as one Markdown table cell: one line, no HTML, no stray emphasis or column breaks."""
    parts = " ".join(text.split()).split("`")
    for i in range(0, len(parts), 2):  # outside `code` spans (inside, Markdown shows every character as it is)
        parts[i] = html.escape(parts[i], quote=False).replace("|", r"\|").replace("*", r"\*")
    return "`".join(parts)


def _slug(prog: str, name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", f"{prog} {name}".lower()).strip("-")


def _dedent(text: str) -> str:
    return textwrap.dedent(text).strip("\n")
