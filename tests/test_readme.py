"""The docs say what the code does: the README's example runs as written, every command in README.md, RESULTS.md
and docs/*.md that runs one of the project's scripts names one that exists with options its parser accepts, the
README's map from equations to code and docs/equations.md name functions and tests that exist, the README's layout
names files that exist, and every relative link of the docs resolves. The docs stay in the repository: README.md
is at most 10,000 bytes, and no document points outside the repository (the rule: OUTSIDE)."""
import ast
import importlib
import io
import os
import pathlib
import re
import shlex
import tokenize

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
    """Whether source defines name: a def, a class, or an assignment at the start of a line (LAMBDA_SEMI = 5.0)."""
    return re.search(rf"^\s*(def|class) {re.escape(name)}\b|^{re.escape(name)}\s*[:=]", source, re.M) is not None


def test_equation_map_names_code_and_tests_that_exist():
    rows = list(equation_map_rows())
    assert len(rows) >= 15, "the README's table from equations to code is missing"
    section = (ROOT / "README.md").read_text().split("## The equations", 1)[1].split("\n## ", 1)[0]
    assert "(docs/equations.md)" in section, "the README's equation map does not link docs/equations.md"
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


def test_equations_doc_gives_every_equation_with_code_and_tests_that_exist():
    """docs/equations.md has each numbered equation, (1) to (12), and Algorithm 1; every `file.py`: `name` it gives
    is defined in that file, and every test_ name it gives is a test."""
    text = (ROOT / "docs" / "equations.md").read_text()
    missing = [f"({n})" for n in range(1, 13) if f"**({n})**" not in text]
    if "**Algorithm 1.**" not in text:
        missing.append("Algorithm 1")
    tests = "\n".join(p.read_text() for p in (ROOT / "tests").glob("test_*.py"))
    for file, names in re.findall(r"`([\w/]+\.py)`: ((?:`[^`]+`(?:,\s+|\s+and\s+)?)+)", text):
        source = (ROOT / file).read_text()
        for name in re.findall(r"`([^`]+)`", names):
            missing += [f"{file} defines no {part}" for part in name.split(".") if not defines(source, part)]
    missing += [f"no test {name}" for name in re.findall(r"`(test_\w+)`", text) if not defines(tests, name)]
    assert not missing, "docs/equations.md: " + ", ".join(missing)


def repository_files(suffix, skip=()):
    """The repository's files ending in suffix, outside hidden folders, runs/, data/, build outputs, a shared/
    folder beside the checkout's files (not the repository's) and the folders named in skip."""
    for folder, subfolders, files in os.walk(ROOT):
        subfolders[:] = sorted(d for d in subfolders if not d.startswith(".") and not d.endswith(".egg-info")
                               and d not in ("runs", "data", "shared", "__pycache__", *skip))
        yield from (pathlib.Path(folder) / f for f in sorted(files) if f.endswith(suffix))


def markdown_files():
    return repository_files(".md")


def test_readme_is_at_most_10_kb():
    size = len((ROOT / "README.md").read_bytes())
    assert size <= 10_000, f"README.md is {size} bytes; each fact beyond its purpose has a home in docs/"


def test_relative_links_resolve():
    broken = []
    for path in markdown_files():
        for target in re.findall(r"\]\(([^)\s]+)\)", path.read_text()):
            if re.match(r"[a-z]+:|#", target):  # a web address, or an anchor of the same page
                continue
            if not (path.parent / target.split("#")[0]).exists():
                broken.append(f"{path.relative_to(ROOT)}: {target}")
    assert not broken, "links to nothing: " + ", ".join(broken)


# A pointer outside the repository: ../shared, or a path through a folder named shared (shared/paper/...).
OUTSIDE = re.compile(r"\.\./shared\b|(?<![\w-])shared/")


def prose_of_module(path):
    """(line, text) of a module's prose: its comments and its bare string statements (the docstrings of the module,
    its classes and functions, and those under dataclass fields, from which the help texts are generated). A string
    the code uses as a value (a path the code looks for data at) is not prose."""
    source = path.read_text()
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            yield token.start[0], token.string
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
            yield node.lineno, node.value.value


def test_no_document_points_outside_the_repository():
    """No *.md of the repository, and no comment or docstring of its modules outside tests/, names a path outside
    it; the one exception is code: a string value such as benchmarks/pusht_table.py's HUMAN_DATA, where a script
    looks for data beside the repository (tests may do the same)."""
    found = [f"{path.relative_to(ROOT)}:{number}" for path in markdown_files()
             for number, line in enumerate(path.read_text().splitlines(), 1) if OUTSIDE.search(line)]
    for path in repository_files(".py", skip=("tests",)):
        found += [f"{path.relative_to(ROOT)}:{number}" for number, text in prose_of_module(path) if OUTSIDE.search(text)]
    assert not found, "pointers outside the repository (name the file and where to download it instead): " + \
        ", ".join(found)
