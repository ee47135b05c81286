"""The docs say what the code does: the README's example runs as written, every command in README.md, RESULTS.md
and docs/*.md that runs one of the project's scripts names one that exists with options its parser accepts, and
the README's map from equations to code names functions and tests that exist."""
import importlib
import pathlib
import re
import shlex

import pytest
import torch

import cli

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", ROOT / "RESULTS.md", *sorted((ROOT / "docs").glob("*.md"))]
PROJECT = {p.stem for p in ROOT.glob("*.py")} | {d.name for d in ROOT.iterdir()
                                                 if d.is_dir() and d.name != "tests" and any(d.glob("*.py"))}
OPERATORS = {"&&", "||", ";", "|"}


def test_readme_example_runs():
    readme = (ROOT / "README.md").read_text()
    (code,) = re.findall(r"```python\n(.*?)```", readme, re.S)
    namespace = {}
    exec(compile(code, "README.md", "exec"), namespace)
    chunk, loss = namespace["chunk"], namespace["loss"]
    assert torch.isfinite(loss) and chunk.shape == (32, 16, 3)
    assert (chunk.norm(dim=-1) - 1).abs().max() < 1e-5


def shell_lines(path):
    """(line number, text) of every shell line of a doc: the lines of its non-Python code blocks, with
    backslash continuations joined, and the inline code spans of its prose."""
    lines, fence, pending = path.read_text().splitlines(), None, None
    for number, line in enumerate(lines, 1):
        if line.lstrip().startswith("```"):
            fence = None if fence is not None else line.strip()[3:].strip()
            continue
        if fence is None:
            yield from ((number, span) for span in re.findall(r"`([^`\n]+)`", line))
        elif fence not in ("python", "py"):
            start, text = pending if pending else (number, "")
            text += line
            if text.endswith("\\"):
                pending = (start, text[:-1] + " ")
            else:
                pending = None
                yield start, text


def project_command(tokens):
    """(module name, argv, how it is run) if tokens run one of the project's scripts, else None."""
    while tokens and re.fullmatch(r"[A-Za-z_]\w*=\S*", tokens[0]):  # MUJOCO_GL=egl python ...
        tokens = tokens[1:]
    if not tokens:
        return None
    if tokens[0] in ("python", "python3"):
        if len(tokens) > 2 and tokens[1] == "-m":
            module = tokens[2]
            return (module, tokens[3:], "-m") if module.split(".")[0] in PROJECT else None
        if len(tokens) > 1 and tokens[1].endswith(".py"):
            return tokens[1], tokens[2:], "file"
        return None
    if tokens[0] == "torchrun":
        for i, token in enumerate(tokens):
            if token.endswith(".py"):
                return token, tokens[i + 1:], "file"
    return None


def documented_commands():
    for path in DOCS:
        if not path.exists():
            continue
        for number, text in shell_lines(path):
            try:
                tokens = shlex.split(text, comments=True)
            except ValueError:  # prose in backticks with an odd quote: not a command
                continue
            segment = []
            for token in tokens + [";"]:
                if token not in OPERATORS:
                    segment.append(token)
                    continue
                found = project_command(segment)
                if found:
                    yield pytest.param(f"{path.name}, line {number}: `{' '.join(segment)}`", *found,
                                       id=f"{path.name}:{number}:{' '.join(segment[:4])}")
                segment = []


@pytest.mark.parametrize("where, target, argv, how", list(documented_commands()))
def test_documented_command_parses(where, target, argv, how, capsys):
    if how == "file":
        file = ROOT / target
        assert file.exists(), f"{where}: there is no {target}"
        assert file.parent == ROOT, f"{where}: run it as python -m {target[:-3].replace('/', '.')}"
        module = file.stem
    else:
        module = target
        file = ROOT.joinpath(*module.split(".")).with_suffix(".py")
        assert file.exists(), f"{where}: there is no module {module} ({file.relative_to(ROOT)})"
    try:
        script = importlib.import_module(module)
    except ModuleNotFoundError as error:
        top = error.name.split(".")[0]
        if top in PROJECT or any(ROOT.glob(f"*/{top}.py")):  # the project's own module, imported wrongly
            pytest.fail(f"{where}: importing {module} fails: {error}")
        pytest.skip(f"{module} needs {error.name}, which is not installed")
    assert hasattr(script, "Args"), f"{where}: {module} has no Args dataclass"
    parts = [(script, argv)]
    if "--" in argv:  # a table script passes what follows -- on to train.py
        split = argv.index("--")
        parts = [(script, argv[:split]), (importlib.import_module("train"), argv[split + 1:])]
    for owner, options in parts:
        try:
            cli.parse(owner.Args, options)
        except SystemExit as exit:
            if exit.code == 0 and ("--help" in options or "-h" in options):
                continue
            message = capsys.readouterr().err.strip().splitlines()
            pytest.fail(f"{where}: {owner.__name__} rejects {options}: {message[-1] if message else exit}")


def equation_map_rows():
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## The equations", 1)[1].split("\n## ", 1)[0]
    for line in section.splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if len(cells) == 4 and "`" in cells[2]:
            yield cells


def defines(source, name):
    return re.search(rf"^\s*(def|class) {re.escape(name)}\b", source, re.M) is not None


def test_equation_map_names_code_and_tests_that_exist():
    rows = list(equation_map_rows())
    assert len(rows) >= 15, "the README's table from equations to code is missing"
    tests = "\n".join(p.read_text() for p in (ROOT / "tests").glob("test_*.py"))
    missing = []
    for equation, _, code, test in rows:
        file, *names = re.findall(r"`([^`]+)`", code)
        source = (ROOT / file).read_text()
        for name in names:
            for part in name.split("(")[0].split("."):  # RMFP.loss, u_theta(head="x1")
                if not defines(source, part):
                    missing.append(f"{equation}: {file} defines no {part}")
        for name in re.findall(r"`([^`]+)`", test):
            found = (ROOT / name).exists() if name.endswith(".py") else defines(tests, name)
            if not found:
                missing.append(f"{equation}: no test {name}")
    assert not missing, "\n".join(missing)


def test_layout_names_files_that_exist():
    readme = (ROOT / "README.md").read_text()
    block = readme.split("## Layout", 1)[1].split("```", 2)[1]
    missing = []
    for line in block.splitlines():
        if not line.strip() or line.startswith(" "):  # a description's second line
            continue
        names = re.split(r"\s{2,}", line)[0].split(", ")
        folder = names[0].rsplit("/", 1)[0] + "/" if names and "/" in names[0].rstrip("/") else ""
        for i, name in enumerate(names):
            path = ROOT / (name if i == 0 or "/" in name else folder + name)
            if not path.exists():
                missing.append(str(path.relative_to(ROOT)))
    assert not missing, f"README's layout names files that do not exist: {', '.join(missing)}"
