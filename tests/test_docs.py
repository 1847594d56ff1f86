"""The docs site: `mkdocs build --strict` of the repository passes, with README.md as the home page, the shipped
experts' recipes included as snippets and one option-reference page per command listing every subcommand; and the
same build fails on a broken link, a broken anchor or a missing snippet (tools/docs_hooks.py, mkdocs.yml)."""

from __future__ import annotations

import html
import importlib
import os
import re
import shutil
import subprocess
import sys
import tomllib
import typing
from pathlib import Path

import pytest

pytest.importorskip("mkdocs")
pytest.importorskip("material")

REPO = Path(__file__).resolve().parent.parent


def mkdocs_build(root: Path, site: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}  # material's banner about MkDocs 2.0, not a build warning
    return subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(root / "mkdocs.yml"),
                           "-d", str(site)], capture_output=True, text=True, env=env, cwd=root, timeout=300)


def subcommands(module: str) -> list[str]:
    """The subcommand names of a CLI module's `Command` union, as tyro.conf.subcommand(NAME) gives them."""
    names = []
    for arm in typing.get_args(importlib.import_module(module).Command):
        names += [m.name for m in typing.get_args(arm)[1:] if isinstance(getattr(m, "name", None), str)]
    return names


def copy_docs_tree(dest: Path) -> Path:
    """What the site is built from, copied: the hook finds README.md, pyproject.toml and the recipes beside it."""
    for name in ("README.md", "mkdocs.yml", "pyproject.toml", "tools/docs_hooks.py"):
        (dest / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(REPO / name, dest / name)
    shutil.copytree(REPO / "docs", dest / "docs")
    for recipe in REPO.glob("experts/*/recipe.sh"):
        (dest / recipe.relative_to(REPO)).parent.mkdir(parents=True)
        shutil.copy(recipe, dest / recipe.relative_to(REPO))
    for watched in ("dpr_data", "dpr_models"):  # mkdocs.yml watches them for `mkdocs serve`: they must exist
        (dest / watched).mkdir()
    return dest


def test_site_builds_strict(tmp_path):
    site = tmp_path / "site"
    r = mkdocs_build(REPO, site)
    assert r.returncode == 0, r.stderr
    home = (site / "index.html").read_text()
    assert "make demo" in home and 'href="loaders/' in home  # README.md, its docs/ links made site links
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert set(scripts) == {"dpr-data", "dpr-train"}
    for prog, target in scripts.items():
        page = (site / "reference" / prog / "index.html").read_text()
        names = subcommands(target.split(":")[0])
        assert len(names) >= 5
        for name in names:  # every subcommand, found from the CLI module, has its section and its options
            assert f'id="{prog}-{name}"' in page, f"{prog} {name} missing from the option reference"
        assert "<th>default</th>" in page and "(required)" not in page  # defaults in their own column
    # the pages' text, highlighted code's spans taken off
    pages = html.unescape(re.sub(r"<[^>]+>", "", "".join(p.read_text() for p in site.glob("*/index.html"))))
    for recipe in REPO.glob("experts/*/recipe.sh"):  # each shipped expert's commands, included from its file
        for line in recipe.read_text().splitlines():
            if line.startswith("dpr-train "):
                assert line in pages, f"{recipe}: {line[:60]}... not in the docs"


def test_strict_build_fails_on_broken_links(tmp_path):
    root = copy_docs_tree(tmp_path / "repo")
    with open(root / "README.md", "a") as f:
        f.write("\nSee [nowhere](docs/nowhere.md) and [no section](docs/scannet.md#no-such-section).\n")
    r = mkdocs_build(root, tmp_path / "site")
    assert r.returncode != 0
    assert "nowhere.md" in r.stderr and "no-such-section" in r.stderr, r.stderr


def test_strict_build_fails_on_a_missing_snippet(tmp_path):
    root = copy_docs_tree(tmp_path / "repo")
    (root / "experts" / "PickCube-v1" / "recipe.sh").unlink()
    r = mkdocs_build(root, tmp_path / "site")
    assert r.returncode != 0
    assert "recipe.sh" in r.stderr, r.stderr
