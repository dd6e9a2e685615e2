"""The documentation against the repository: links resolve, the README stays short, its set-up
commands are the ones CI runs, every option shown exists, and the reference tables name every
configuration key and log field the code has."""

from __future__ import annotations

import dataclasses
import re
import subprocess
from pathlib import Path
from typing import Any

import pytest
import typer.main

from twip_hil.cli import app
from twip_hil.controller import HInfWeights
from twip_hil.host.config import RANGES, DrivesConfig, ImuConfig, LoopConfig
from twip_hil.model import TwipParams
from twip_hil.record.schemas import SCHEMAS

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
PAGES = [README, *DOCS]

MAIN_JOB = (
    "python3 -m venv .venv && .venv/bin/pip install -e . && "
    ".venv/bin/twip-hil run --theta0 20 --duration 10"
)
TESTS_JOB = (
    'python3 -m venv .venv && .venv/bin/pip install -e ".[test]" && .venv/bin/python -m pytest'
)

LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def _slug(heading: str) -> str:
    """GitHub's anchor for a Markdown heading."""
    text = heading.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    return {
        _slug(line.lstrip("#"))
        for line in page.read_text(encoding="utf-8").splitlines()
        if line.startswith("#")
    }


def _links(page: Path) -> list[str]:
    return LINK.findall(page.read_text(encoding="utf-8"))


def test_there_are_pages_to_check():
    assert len(DOCS) >= 10
    assert all(_links(page) for page in PAGES if page.name != "layout.md")


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_links_to_files_resolve(page):
    for target in _links(page):
        if re.match(r"[a-z]+:", target):
            continue  # a web address
        path, _, anchor = target.partition("#")
        resolved = (page.parent / path).resolve() if path else page
        assert resolved.is_file(), f"{page.name}: link to {target!r}: no such file"
        assert ROOT in resolved.parents, f"{page.name}: link to {target!r} leaves the repo"
        if anchor and resolved.suffix == ".md":
            assert anchor in _anchors(resolved), f"{page.name}: no heading for {target!r}"


def test_readme_is_at_most_200_lines():
    assert len(README.read_text(encoding="utf-8").splitlines()) <= 200


def test_readme_keeps_both_set_up_commands_byte_for_byte():
    lines = [line.strip() for line in README.read_text(encoding="utf-8").splitlines()]
    assert MAIN_JOB in lines
    assert TESTS_JOB in lines


def test_ci_runs_the_readme_test_command():
    """Each step of the README's test command is a line of .ci/run (pip's --quiet aside)."""
    ci = [
        " ".join(word for word in line.split() if word != "--quiet")
        for line in (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    ]
    for step in TESTS_JOB.split(" && "):
        assert step in ci, f".ci/run does not run {step!r}"


def _repo_text_files() -> list[Path]:
    listed = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    files = []
    for name in listed:
        path = ROOT / name
        if path.is_file() and path.suffix not in {".png", ".mcap", ".parquet"}:
            files.append(path)
    return files


def test_nothing_names_references_outside_the_repo():
    forbidden = ["DESIGN" + ".md", "specs" + "/"]
    files = _repo_text_files()
    assert README in files
    for path in files:
        text = path.read_text(encoding="utf-8", errors="replace")
        for word in forbidden:
            assert word not in text, f"{path.relative_to(ROOT)} names {word!r}"


def _commands() -> dict[str, Any]:
    """The click commands the typer application builds, by name."""
    return dict(typer.main.get_command(app).commands)


def _shown_options(text: str) -> list[tuple[str, str]]:
    """(command, option) for every `--option` shown after `twip-hil COMMAND` in one code
    span or code line."""
    spans = re.findall(r"`([^`\n]+)`", text)
    for line in text.splitlines():
        if line.startswith("    ") and line.strip().startswith("[") and spans:
            spans[-1] += " " + line.strip()  # a synopsis continued
        elif line.startswith("    "):
            spans.append(line)
    shown = []
    for span in spans:
        for match in re.finditer(r"twip-hil ([a-z]+)((?:(?!twip-hil ).)*)", span):
            for option in re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", match.group(2)):
                shown.append((match.group(1), option))
    return shown


def test_every_option_shown_exists():
    commands = _commands()
    shown = [pair for page in PAGES for pair in _shown_options(page.read_text(encoding="utf-8"))]
    assert ("run", "--duration") in shown
    for command, option in shown:
        assert command in commands, f"no command twip-hil {command}"
        names = {name for param in commands[command].params for name in param.opts}
        assert option in names | {"--help"}, f"twip-hil {command} has no {option}"


def test_every_command_is_in_the_readme():
    readme = README.read_text(encoding="utf-8")
    for command in _commands():
        assert f"**{command}**" in readme


def test_configuration_page_names_every_key():
    page = (ROOT / "docs" / "configuration.md").read_text(encoding="utf-8")
    sections = {
        "loop": LoopConfig,
        "imu": ImuConfig,
        "drives": DrivesConfig,
        "params": TwipParams,
        "weights": HInfWeights,
    }
    assert set(RANGES) <= set(sections)
    for section, cls in sections.items():
        assert f"### `[{section}]`" in page
        for field in dataclasses.fields(cls):
            assert f"`{field.name}`" in page, f"[{section}] {field.name} is not documented"
        for key in RANGES.get(section, {}):
            assert f"`{key}`" in page


def test_log_format_page_names_every_schema_and_field():
    page = (ROOT / "docs" / "log-format.md").read_text(encoding="utf-8")
    for name, schema in SCHEMAS.items():
        assert f"`{name}`" in page
        for field in schema["properties"]:
            assert f"`{field}`" in page, f"{name}.{field} is not documented"


def _table_defaults(page: str) -> dict[tuple[str, str], str]:
    """(section, key) -> the default column of the configuration page's tables."""
    defaults = {}
    section = ""
    for line in page.splitlines():
        heading = re.fullmatch(r"### `\[(\w+)\]`", line)
        if heading:
            section = heading.group(1)
            continue
        cells = [cell.strip() for cell in line.strip("|").split("|")]
        if section and line.startswith("| `") and len(cells) >= 3:
            keys = re.findall(r"`(\w+)`", cells[0])
            values = [v.strip().strip("`") for v in cells[1].split(",")]
            if len(values) != len(keys):
                values = values[:1] * len(keys)
            for key, value in zip(keys, values, strict=True):
                defaults[(section, key)] = value
    return defaults


def test_configuration_defaults_are_the_printed_ones():
    """The default column says what `run --print-config` prints ("unset" where it is)."""
    from twip_hil.host.config import RunConfig

    documented = _table_defaults((ROOT / "docs" / "configuration.md").read_text(encoding="utf-8"))
    section = ""
    checked = 0
    for line in RunConfig().to_toml().splitlines():
        if line.startswith("["):
            section = line.strip("[]")
        elif "(unset)" in line:
            key = line.lstrip("# ").split(" =")[0]
            assert documented[(section, key)] == "unset", f"[{section}] {key}"
            checked += 1
        elif " = " in line:
            key, value = line.split(" = ", 1)
            assert documented[(section, key)] == value, f"[{section}] {key}"
            checked += 1
    assert checked >= 50
