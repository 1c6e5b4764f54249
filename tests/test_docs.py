"""The documentation: the MkDocs site builds with no warning, the commands in its code blocks (and
README's) name configs, scripts, benchmark modules, subcommands and make targets that exist,
README stays short with its two-command quick start, and the config table of docs/config.md is
the one `jaxapic.config.describe()` generates (docs/gen_config_table.py writes it).

Each check is a function over Markdown text, and each is also run on a broken page here, so a
check that could never fail would show.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
README_MAX_LINES = 200
QUICK_START = ["make demo", "make test"]

FENCE = re.compile(r"^[ \t]*(```|~~~)[ \t]*([\w+-]*)[^\n]*\n(.*?)^[ \t]*\1[ \t]*$", re.M | re.S)
INLINE = re.compile(r"`([^`\n]+)`")
SHELL_LANGUAGES = {"", "sh", "bash", "shell", "console"}
COMMAND_WORDS = ("jaxapic", "python", "python3", "make")
CONFIG_PATH = re.compile(r"(?<![\w/.])configs/[\w./-]+\.toml\b")
SCRIPT_PATH = re.compile(r"(?<![\w/.])(?:experiments|benchmarks|tests|docs)/[\w./-]+\.py\b")


def _load_generator():
    spec = importlib.util.spec_from_file_location("gen_config_table", ROOT / "docs" / "gen_config_table.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def make_targets(makefile: Path = ROOT / "Makefile") -> set[str]:
    """Every explicit target of the Makefile (rules, not variable assignments)."""
    targets = set()
    for line in makefile.read_text().splitlines():
        match = re.match(r"^([A-Za-z][\w.-]*(?:\s+[A-Za-z][\w.-]*)*)\s*:(?!=)", line)
        if match:
            targets.update(match.group(1).split())
    return targets


def cli_subcommands(package: Path = ROOT / "jaxapic") -> set[str]:
    """The `jaxapic` subcommands: every ``add_parser("name"`` in the package, wherever the CLI lives."""
    names = set()
    for path in package.rglob("*.py"):
        names.update(re.findall(r"add_parser\(\s*[\"']([\w-]+)[\"']", path.read_text()))
    return names


def command_texts(markdown: str) -> list[str]:
    """The shell commands of a page: every line of its shell code blocks (continuations joined,
    comments dropped) and every inline code span that starts with a command word."""
    commands = []
    for match in FENCE.finditer(markdown):
        if match.group(2).lower() not in SHELL_LANGUAGES:
            continue
        joined = re.sub(r"\\\n\s*", " ", match.group(3))
        commands += [line.split(" #")[0].strip() for line in joined.splitlines()]
    prose = FENCE.sub("", markdown)
    for span in INLINE.findall(prose):
        first = span.split()[0] if span.split() else ""
        if first.startswith(".venv/bin/") or first in COMMAND_WORDS:
            commands.append(span.strip())
    return [c for c in commands if c]


def _module_exists(module: str, root: Path) -> bool:
    path = root.joinpath(*module.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def missing_names(markdown: str, root: Path = ROOT, targets: set[str] | None = None,
                  subcommands: set[str] | None = None) -> list[str]:
    """What the page's commands name that does not exist: configs/*.toml files (also in Python
    code blocks), experiments/, benchmarks/, tests/ and docs/ scripts, ``python -m benchmarks.X``
    modules, ``jaxapic`` subcommands and ``make`` targets."""
    targets = make_targets(root / "Makefile") if targets is None else targets
    subcommands = cli_subcommands(root / "jaxapic") if subcommands is None else subcommands
    problems = []
    code = [m.group(3) for m in FENCE.finditer(markdown)] + INLINE.findall(FENCE.sub("", markdown))
    for text in code:
        for path in CONFIG_PATH.findall(text):
            if not (root / path).is_file():
                problems.append(f"no config {path}")
    for command in command_texts(markdown):
        for path in SCRIPT_PATH.findall(command):
            if not (root / path).is_file():
                problems.append(f"no script {path} (in `{command}`)")
        try:
            words = shlex.split(command)
        except ValueError:
            words = command.split()
        while words and re.match(r"^\w+=", words[0]):  # VAR=value before the command
            words = words[1:]
        if not words:
            continue
        program, args = Path(words[0]).name, words[1:]
        if program in ("python", "python3") and args[:1] == ["-m"] and len(args) > 1:
            module, args = args[1], args[2:]
            if module.split(".")[0] == "benchmarks" and not _module_exists(module, root):
                problems.append(f"no benchmark module {module} (in `{command}`)")
            program = "jaxapic" if module == "jaxapic" else None
        if program == "jaxapic" and args and re.fullmatch(r"[a-z][\w-]*", args[0]):
            if args[0] not in subcommands:
                problems.append(f"no jaxapic subcommand {args[0]!r} (in `{command}`)")
        if program == "make":
            for word in args:
                if not word.startswith("-") and "=" not in word and word not in targets:
                    problems.append(f"no make target {word!r} (in `{command}`)")
    return problems


def quick_start_commands(readme: str) -> list[str]:
    """The commands of README's quick start: its code blocks, comments dropped."""
    match = re.search(r"^## Quick start\s*$(.*?)(?=^## |\Z)", readme, re.M | re.S)
    if match is None:
        return []
    commands = []
    for block in FENCE.finditer(match.group(1)):
        commands += [line.split("#")[0].strip() for line in block.group(3).splitlines()]
    return [c for c in commands if c]


def mkdocs_build(config: Path, site: Path) -> tuple[int, str]:
    """`mkdocs build --strict` of `config` into `site`: the exit status and the log."""
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file",
                           str(config), "--site-dir", str(site)], cwd=config.parent,
                          capture_output=True, text=True, env=env, timeout=120)
    return done.returncode, done.stdout + done.stderr


def build_problems(returncode: int, log: str) -> list[str]:
    """Why a build does not pass: a non-zero exit status or any warning or error in its log."""
    problems = [line for line in log.splitlines() if re.match(r"^\s*(WARNING|ERROR)\b", line)]
    if returncode != 0:
        problems.append(f"mkdocs exited with status {returncode}")
    return problems


# --- the checks on the repository ---


def test_site_builds_strict_with_no_warning(tmp_path):
    returncode, log = mkdocs_build(ROOT / "mkdocs.yml", tmp_path / "site")
    assert build_problems(returncode, log) == [], log
    assert (tmp_path / "site" / "api" / "index.html").is_file()


def test_every_page_is_in_the_nav():
    nav = (ROOT / "mkdocs.yml").read_text()
    for page in PAGES[1:]:
        assert f" {page.name}" in nav, f"{page.name} is not in mkdocs.yml's nav"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_commands_name_what_exists(page):
    assert missing_names(page.read_text()) == []


def test_the_checked_commands_are_found():
    """The parser sees the commands it is meant to check (else the check above passes vacuously)."""
    text = "\n".join(p.read_text() for p in PAGES)
    commands = command_texts(text)
    assert any(c.startswith(".venv/bin/jaxapic run configs/") for c in commands)
    assert any(re.match(r"python -m benchmarks\.\w", c) for c in commands)
    assert any(c.startswith("python experiments/") for c in commands)
    assert "make docs" in [c.split(" #")[0].strip() for c in commands]
    assert {"run", "sweep", "grad", "plot", "render", "info", "config"} <= cli_subcommands()
    assert {"demo", "test", "docs", "bench"} <= make_targets()


def test_readme_is_short_with_a_two_command_quick_start():
    text = README.read_text()
    assert len(text.splitlines()) <= README_MAX_LINES
    assert quick_start_commands(text) == QUICK_START


def test_readme_links_and_images_exist():
    """README is not part of the site build, so its relative links are checked here."""
    targets = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", README.read_text())
    relative = [t for t in targets if "://" not in t]
    assert relative, "README links into docs/"
    assert [t for t in relative if not (ROOT / t).exists()] == []


def test_config_table_is_generated_from_describe():
    """docs/config.md's key table is `jaxapic config --describe`, as generated (python
    docs/gen_config_table.py rewrites it)."""
    from jaxapic.app.config import describe

    gen = _load_generator()
    table, expected = gen.table_in((ROOT / "docs" / "config.md").read_text()), describe()
    stale = sorted(set(table.splitlines()) ^ set(expected.splitlines()))
    assert table == expected, ("docs/config.md's table differs from describe() (run python "
                               "docs/gen_config_table.py); rows in one only:\n" + "\n".join(stale))


# --- each check fails on a broken page ---


def test_command_check_fails_on_names_that_do_not_exist():
    page = """
```sh
.venv/bin/jaxapic run configs/no_such_scene.toml --out results/x.h5
jaxapic frobnicate configs/mpm88.toml
python experiments/no_such_experiment.py --out results/x
python -m benchmarks.no_such_benchmark
JAXAPIC_X=1 make no-such-target
```

```python
exp = build(load_config("configs/also_missing.toml"))
import jaxapic as ja
```

Inline: `python benchmarks/no_such_script.py` and `make test`.
"""
    problems = missing_names(page)
    for name in ("configs/no_such_scene.toml", "'frobnicate'", "experiments/no_such_experiment.py",
                 "benchmarks.no_such_benchmark", "'no-such-target'", "configs/also_missing.toml",
                 "benchmarks/no_such_script.py"):
        assert any(name in p for p in problems), (name, problems)
    assert len(problems) == 7, problems  # `import jaxapic as ja`, `make test`, mpm88.toml pass


def test_quick_start_check_fails_on_a_third_command():
    readme = "# x\n\n## Quick start\n\n```sh\nmake demo  # a\nmake test\nmake bench\n```\n\n## Next\n"
    assert quick_start_commands(readme) != QUICK_START
    assert quick_start_commands(readme.replace("make bench\n", "")) == QUICK_START


def test_config_table_check_fails_on_a_stale_table():
    gen = _load_generator()
    page = (ROOT / "docs" / "config.md").read_text()
    table = gen.table_in(page)
    stale = gen.with_table(page, table.replace("| `seed` | `0` |", "| `seed` | `1` |"))
    assert gen.table_in(stale) != table
    assert gen.with_table(stale, table) == page
    with pytest.raises(ValueError, match="BEGIN config table"):
        gen.table_in(page.replace(gen.END, ""))


def test_build_check_fails_on_a_broken_link(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "index.md").write_text("# x\n\n[gone](missing.md)\n")
    (tmp_path / "mkdocs.yml").write_text("site_name: x\ndocs_dir: docs\nstrict: true\n")
    returncode, log = mkdocs_build(tmp_path / "mkdocs.yml", tmp_path / "site")
    assert any("missing.md" in p for p in build_problems(returncode, log)), log
