"""Every docstring example runs and prints what it shows; the docs a newcomer reads are
short, and every file, module, command and flag they name exists."""

from __future__ import annotations

import ast
import doctest
import functools
import importlib
import json
import re
import shlex
import subprocess
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_OF = {
    "vlar_torchrl": "vlar_torchrl",
    "envs": "vlar_torchrl.envs",
    "trainers": "vlar_torchrl.trainers",
}


def _modules_with_examples():
    for folder, package in PACKAGE_OF.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            if ">>>" not in path.read_text():
                continue
            parts = path.relative_to(ROOT / folder).with_suffix("").parts
            yield ".".join((package, *parts))


MODULES = list(_modules_with_examples())


def test_examples_are_found():
    assert "vlar_torchrl.search.planner" in MODULES and "vlar_torchrl.reasoner" in MODULES


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # examples that write files write them here
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # and their mkdtemp() folders
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0
    assert result.failed == 0, f"{result.failed} docstring example(s) of {name} failed"


# ---------------------------------------------------------------------------------------
# The pages a newcomer reads: their size, and that what they name exists.

DOC_PAGES = [ROOT / "README.md", ROOT / "BENCHMARKS.md", *sorted((ROOT / "docs").glob("*.md"))]
#: repository folders whose paths the docs may name (``runs/``, ``data/``... are made by
#: the commands the docs show, so they are not checked)
REPO_FOLDERS = ("vlar_torchrl", "envs", "trainers", "bench", "docs", "examples", "tests")
PATH_RE = re.compile(
    r"(?<![\w./-])((?:" + "|".join(REPO_FOLDERS) + r")/[\w./-]*[\w/])"
    r"|(?<![\w./-])((?:README|BENCHMARKS)\.md|pyproject\.toml|dev\.sh)\b"
)
LINK_RE = re.compile(r"\]\(([^)\s]+)\)")
MODULE_RE = re.compile(r"(?<![\w.])(vlar_torchrl(?:\.\w+)+)")
CODE_BLOCK_RE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)
INLINE_CODE_RE = re.compile(r"(?<!`)`([^`\n]+)`(?!`)")
#: what was removed from the project: the docs name it only in docs/experiments.md
REMOVED = (
    "committee",
    "collect-branches",
    "collect-siblings",
    "success-head",
    "image-world-model",
    "ImageWorldModel",
    "LatentProgressValue",
    "state_history",
    "state-history",
    "linear-skip",
    "search-rounds",
    "search_rounds",
    "correction-rate",
    "correction_rate",
    "success-weight",
    "success_weight",
    "lr-schedule",
    "disagreement_penalty",
    "success_margin",
    "world_model_combine",
)


def _text(page: Path) -> str:
    return page.read_text()


def _name(page: Path) -> str:
    return str(page.relative_to(ROOT))


def test_readme_and_benchmarks_are_short():
    readme = len(_text(ROOT / "README.md").splitlines())
    benchmarks = len(_text(ROOT / "BENCHMARKS.md").splitlines())
    assert readme <= 250, f"README.md has {readme} lines (at most 250)"
    assert benchmarks <= 600, f"BENCHMARKS.md has {benchmarks} lines (at most 600)"


def test_the_readme_indexes_every_docs_page():
    readme = _text(ROOT / "README.md")
    missing = [p.name for p in (ROOT / "docs").glob("*.md") if f"(docs/{p.name})" not in readme]
    assert not missing, f"README.md's index does not link {missing}"


@pytest.mark.parametrize("page", DOC_PAGES, ids=_name)
def test_every_path_the_docs_name_exists(page):
    text = _text(page)
    named = {m.group(1) or m.group(2) for m in PATH_RE.finditer(text)}
    missing = sorted(p for p in named if not (ROOT / p.rstrip(".")).exists())
    for target in LINK_RE.findall(text):
        if "://" in target or target.startswith("#"):
            continue
        path = target.split("#")[0]
        if path and not (page.parent / path).exists():
            missing.append(target)
    assert not missing, f"{_name(page)} names paths that do not exist: {missing}"


def _resolves(dotted: str) -> bool:
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError:
            continue
        for attr in parts[i:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


@pytest.mark.parametrize("page", DOC_PAGES, ids=_name)
def test_every_module_the_docs_name_imports(page):
    text = _text(page)
    named = {m.rstrip(".") for m in MODULE_RE.findall(text)}
    for block in _python_blocks(text):
        tree = ast.parse(block)  # every Python example is valid Python
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module.startswith("vlar_torchrl"):
                named.update(f"{node.module}.{alias.name}" for alias in node.names)
    missing = sorted(name for name in named if not _resolves(name))
    assert not missing, f"{_name(page)} names modules or names that do not exist: {missing}"


def _python_blocks(text: str) -> list[str]:
    return [body for lang, body in CODE_BLOCK_RE.findall(text) if lang == "python"]


def _commands(text: str) -> list[list[str]]:
    """The shell commands of a page: its code blocks' lines (continuations joined, quotes
    spanning lines kept together, comments dropped) and its inline code, as tokens."""
    commands, pending = [], ""
    for lang, body in CODE_BLOCK_RE.findall(text):
        if lang not in ("", "bash", "sh"):
            continue
        for line in body.splitlines():
            pending = f"{pending}\n{line}" if pending else line
            if pending.endswith("\\"):
                pending = pending[:-1]
                continue
            try:
                tokens = shlex.split(pending, comments=True)
            except ValueError:  # an open quote: the command goes on
                continue
            commands.append(tokens)
            pending = ""
    for span in INLINE_CODE_RE.findall(text):
        try:
            commands.append(shlex.split(span))
        except ValueError:
            continue
    return commands


@functools.cache
def _vlar_flags() -> dict[str, set[str]]:
    """Every ``vlar`` command (``train value`` for the nested ones) and its flags."""
    import typing
    import warnings

    import tyro

    from vlar_torchrl.cli import _commands as cli_commands

    def flags(cls) -> set[str]:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            parser = tyro.extras.get_parser(cls)
        return {s for action in parser._actions for s in action.option_strings}

    found = {}
    for name, cls in cli_commands().items():
        if typing.get_origin(cls) is typing.Union:
            for member in typing.get_args(cls):
                sub_cls, marker = typing.get_args(member)
                found[f"{name} {marker.name}"] = flags(sub_cls)
        else:
            found[name] = flags(cls)
    return found


@functools.cache
def _bench_flags() -> set[str]:
    """The flags of every bench script: its argparse ``add_argument`` calls, or the tyro
    parser of the config it hands to ``tyro.cli``."""
    import warnings

    import tyro
    from bench_scripts import load_bench_script

    flags = set()
    for path in sorted((ROOT / "bench").glob("*.py")):
        source = path.read_text()
        flags |= set(re.findall(r"add_argument\(\s*\"(--[\w-]+)\"", source))
        for name in re.findall(r"tyro\.cli\(\s*(\w+)", source):
            config = getattr(load_bench_script(path.stem), name)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                parser = tyro.extras.get_parser(config)
            flags |= {s for action in parser._actions for s in action.option_strings}
    return flags


def _flag(token: str) -> str | None:
    token = token.strip("[]()")
    if not re.fullmatch(r"--[a-z][a-z0-9.-]*(=.*)?", token):
        return None
    return token.split("=")[0]


def _wrong(tokens: list[str]) -> list[str]:
    """What one command names that does not exist: a ``vlar`` command or its flag, a flag
    of a bench script, a ``./dev.sh`` job, or a flag named alone in prose."""
    known, bench = _vlar_flags(), _bench_flags()
    tokens = [t for t in tokens if t != "time"]
    if not tokens:
        return []
    if tokens[0] in ("vlar", ".venv/bin/vlar") and len(tokens) > 1:
        command = tokens[1]
        if command == "train" and len(tokens) > 2:
            command = f"train {tokens[2]}"
        if command.split()[-1].isupper():  # a placeholder: vlar COMMAND --help
            return []
        if command not in known:
            groups = {name.split()[0] for name in known}
            return [] if command in groups and len(tokens) == 2 else [f"vlar {command}"]
        flags = [_flag(t) for t in tokens[2:]]
        return [f"vlar {command} {f}" for f in flags if f and f not in known[command]]
    if tokens[0] == "python" and len(tokens) > 1 and tokens[1].startswith("bench/"):
        return [f"{tokens[1]} {f}" for f in map(_flag, tokens[2:]) if f and f not in bench]
    if tokens[0] == "./dev.sh":
        jobs = re.findall(r"^  (\w+)\)", (ROOT / "dev.sh").read_text(), re.M)
        return [] if tokens[1:2] and tokens[1] in jobs else [" ".join(tokens[:2])]
    every_flag = set().union(*known.values(), bench)
    return [f for f in map(_flag, tokens) if f and f not in every_flag]


@pytest.mark.parametrize("page", DOC_PAGES, ids=_name)
def test_every_vlar_command_and_flag_the_docs_name_exists(page):
    wrong = sorted({w for tokens in _commands(_text(page)) for w in _wrong(tokens)})
    assert not wrong, f"{_name(page)} names commands or flags that do not exist: {wrong}"


@pytest.mark.parametrize("page", DOC_PAGES, ids=_name)
def test_the_docs_present_no_removed_option(page):
    if page.name == "experiments.md":  # the page of what was tried and dropped
        return
    text = _text(page)
    named = [word for word in REMOVED if word in text]
    assert not named, f"{_name(page)} names what was removed (see docs/experiments.md): {named}"


@pytest.mark.parametrize("page", DOC_PAGES, ids=_name)
def test_the_docs_name_no_machine_path(page):
    text = _text(page)
    assert not re.search(r"(?<![\w.])/(?:work|home|tmp|root)/", text), _name(page)


@pytest.mark.parametrize("page", DOC_PAGES, ids=_name)
def test_the_policy_options_the_docs_show_are_valid(page):
    """Every ``--policy-args`` JSON object of a ``vlar`` command passes the check
    ``vlar eval`` runs before it builds anything (its keys, types and required options)."""
    from vlar_torchrl.policies import check_policy_args, load_policy_factory

    checked = 0
    for tokens in _commands(_text(page)):
        if tokens[:1] != ["vlar"] or "--policy-args" not in tokens or "--policy" not in tokens:
            continue
        options = tokens[tokens.index("--policy-args") + 1]
        if not options.startswith("{"):  # a file of options
            continue
        policy = tokens[tokens.index("--policy") + 1]
        if ":" in policy:  # the user's own factory, by import path
            continue
        check_policy_args(load_policy_factory(policy), json.loads(options), policy)
        checked += 1
    if page.name in ("README.md", "reasoner.md"):
        assert checked > 0


def test_the_readme_python_example_is_a_valid_spec():
    """The README's reasoner example decodes to the default horizon search, gated."""
    from vlar_torchrl.components import ReasonerSpec

    (block,) = _python_blocks(_text(ROOT / "README.md"))
    call = next(
        node
        for node in ast.walk(ast.parse(block))
        if isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "from_dict"
    )
    spec = ReasonerSpec.from_dict(ast.literal_eval(call.args[0]))
    assert spec.planner.type == "horizon" and spec.alpha is None
    assert spec.world_model.type == "state-ensemble" and spec.value.type == "progress"
    # gated by default for its learned value, as the pipeline's learned columns are
    from vlar_torchrl.values import ProgressValue, ProgressValueConfig

    gated = spec.planner.horizon.for_value(ProgressValue(ProgressValueConfig()))
    assert (gated.value_weight, gated.min_improvement) == (0.5, 0.1)


def _benchmark_tables() -> list[tuple[str, str]]:
    """BENCHMARKS.md's sections that hold a table, as (heading, text)."""
    chunks = re.split(r"^(#{2,3} .*)$", _text(ROOT / "BENCHMARKS.md"), flags=re.M)
    pairs = zip(chunks[1::2], chunks[2::2])
    return [(heading, body) for heading, body in pairs if "|---" in body]


def test_every_benchmark_table_says_when_where_and_how():
    tables = _benchmark_tables()
    assert len(tables) >= 10
    for heading, body in tables:
        assert re.search(r"Measured 20\d\d-\d\d-\d\d", body), f"{heading}: no date"
        assert re.search(r"`[0-9a-f]{7}`", body), f"{heading}: no commit"
        assert "```" in body, f"{heading}: no command"
        bullets = [line for line in body.splitlines() if line.startswith("* ")]
        assert len(bullets) <= 3, f"{heading}: {len(bullets)} bullets of reading (at most 3)"


def test_the_commits_the_docs_cite_exist():
    git = ["git", "-C", str(ROOT)]
    shallow = subprocess.run([*git, "rev-parse", "--is-shallow-repository"], capture_output=True)
    if shallow.returncode != 0 or shallow.stdout.strip() != b"false":
        pytest.skip("needs the repository's whole history")
    cited = set()
    for page in (ROOT / "BENCHMARKS.md", ROOT / "docs" / "experiments.md"):
        cited.update(re.findall(r"`([0-9a-f]{7})`", _text(page)))
    missing = [c for c in sorted(cited) if subprocess.run([*git, "cat-file", "-e", c]).returncode]
    assert not missing, f"cited commits not in the history: {missing}"
