"""envs/__init__.py: the task interface (options, defaults, errors), the shared windows and table layout, and the
import graph of envs/ (no circles, no sys.path edits anywhere in the project)."""
import ast
import importlib.util

import numpy as np
import pytest

import envs
from conftest import ROOT


def test_windows_pad_within_each_episode():
    obs = np.arange(7, dtype=float)[:, None]  # step k observes k
    o, a = envs.windows(obs, obs * 10, np.array([3, 7]), obs_horizon=2, horizon=3)
    np.testing.assert_array_equal(o[:, :, 0], [[0, 0], [0, 1], [1, 2], [3, 3], [3, 4], [4, 5], [5, 6]])
    np.testing.assert_array_equal(a[:, :, 0], [[0, 10, 20], [10, 20, 20], [20, 20, 20], [30, 40, 50],
                                               [40, 50, 60], [50, 60, 60], [60, 60, 60]])
    # the windows' first actions are the demonstrated actions, each once (train.py centres the prior on them)
    np.testing.assert_array_equal(a[:, 0, 0], obs[:, 0] * 10)
    frames = np.arange(7 * 4).reshape(7, 2, 2)  # a dict of observations is windowed key by key
    views, chunks = envs.windows({"state": obs, "image": frames}, obs * 10, np.array([3, 7]), 2, 3)
    np.testing.assert_array_equal(views["state"], o)
    np.testing.assert_array_equal(views["image"][4], frames[[3, 4]])
    np.testing.assert_array_equal(chunks, a)


def test_options_take_the_tasks_defaults_and_name_what_is_wrong():
    lasa = envs.load("lasa")
    assert lasa.options() == envs.Options("WShape", "state", 0, None, None)
    assert lasa.options(data="CShape", episodes=3).data == "CShape"
    with pytest.raises(ValueError, match="--obs must be one of state on lasa, got 'image'"):
        lasa.options(obs="image")
    with pytest.raises(ValueError, match="--holdout applies to recorded arm episodes"):
        lasa.options(holdout=2)
    with pytest.raises(ValueError, match="--episodes and --horizon >= 1"):
        lasa.options(episodes=0)
    with pytest.raises(ValueError, match="unknown task 'lsaa'; choose one of lasa, pusht"):
        envs.load("lsaa")
    yam = envs.load("yam")
    assert yam.options(holdout=2) == envs.Options("data/yam", "cameras", 2, None, None)
    assert yam.run_name(yam.options()) == "yam" and lasa.run_name(lasa.options(data="GShape")) == "lasa-GShape"


def test_a_missing_default_is_recorded_by_the_tasks_expert_and_only_the_default(tmp_path, monkeypatch):
    calls = []
    fake = type("Expert", (), {"record_default": staticmethod(lambda name, options: calls.append((name, options)))})
    monkeypatch.setattr(envs.importlib, "import_module", lambda name: fake)
    task = envs.Task("t", None, 2, 16, 8, 1, data=str(tmp_path / "default.npz"), obs_kinds=("state",),
                     windows=lambda options: options.data, evaluate=None, table=None, expert="envs.t_expert")
    assert task.training_data(task.options()) == str(tmp_path / "default.npz")
    assert calls == [("t", task.options())]
    assert task.training_data(task.options(data=str(tmp_path / "other.npz"))) == str(tmp_path / "other.npz")
    assert len(calls) == 1  # a file the user names is never generated


def test_each_task_takes_the_papers_prior():
    # Sec. III-C: "unless stated otherwise" the wrapped Gaussian; Sec. IV: the hemisphere on LASA, and Kitchen's
    # table rows are -uni and -hemi only
    stated = {"lasa": "hemi", "kitchen": "hemi"}
    for name in ("lasa", "pusht", "kitchen", "yam", "toolhang", "transport", "lerobot"):
        assert envs.load(name).prior == stated.get(name, "wrapped"), name
        # and the pole weight on the endpoint head only (Sec. III-B-2), but on Push-T where it measured better
        assert envs.load(name).weight_velocity == (name == "pusht"), name


def test_nfe_table_layout():
    results = [{"nfe": 1, "dtw": 0.01234, "jerk": 12.34}, {"nfe": 10, "dtw": 0.5, "jerk": 2761.4}]
    text = envs.nfe_table("RMF-x1", results, (("DTW", "dtw", 7, ".4f"), ("Jerk", "jerk", 7, ".1f")))
    assert text.splitlines() == ["Method    | NFE 1          | NFE 10         ",
                                 "          | DTW     Jerk   | DTW     Jerk   ",
                                 "RMF-x1    | 0.0123  12.3   | 0.5000  2761.4 "]
    one = envs.nfe_table("RFM", [{"nfe": 2, "coverage": 41.25}], (("coverage", "coverage", 8, ".1f"),))
    assert one.splitlines() == ["Method    | NFE 2   ", "RFM       | 41.2    "]


@pytest.mark.parametrize("name", envs.TASK_NAMES)
def test_every_task_answers_the_same_interface(name):
    """Each task on its own: a missing simulator skips only the tasks of its extra (envs.EXTRAS), and a task
    without an extra (LASA, the YAM arm) must load."""
    try:
        task = envs.load(name)
    except ModuleNotFoundError as missing:
        if name not in envs.EXTRAS or f'pip install -e ".[{envs.EXTRAS[name]}]"' not in str(missing):
            raise
        pytest.skip(f"--task {name} needs the {envs.EXTRAS[name]} extra ({missing.name} is missing)")
    assert isinstance(task, envs.Task) and task.name == name
    assert callable(task.windows) and callable(task.evaluate) and callable(task.table)
    assert task.obs_kinds and task.epochs > 0 and task.Ta <= task.Tp
    assert task.expert == "" or importlib.util.find_spec(task.expert) is not None


def imports_of(path):
    """The project modules a file imports, as dotted names."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def test_envs_import_no_circle():
    modules = {f"envs.{p.stem}": p for p in (ROOT / "envs").glob("*.py") if p.stem != "__init__"}
    graph = {m: {n for n in imports_of(p) if n in modules and n != m} for m, p in modules.items()}

    def reaches(start, goal, seen=()):
        return any(n == goal or (n not in seen and reaches(n, goal, (*seen, n))) for n in graph[start])
    assert not [m for m in graph if reaches(m, m)], graph


def edits_sys_path(source):
    """Whether Python source changes the module search path: sys.path assigned, deleted, its items set or its
    list methods that change it called, `from sys import path`, a name bound to sys.path, or site.addsitedir."""
    def is_path(node):
        return (isinstance(node, ast.Attribute) and node.attr == "path" and isinstance(node.value, ast.Name)
                and node.value.id == "sys")
    for node in ast.walk(ast.parse(source)):
        targets = {ast.Assign: lambda n: n.targets, ast.AugAssign: lambda n: [n.target],
                   ast.AnnAssign: lambda n: [n.target], ast.Delete: lambda n: n.targets}.get(type(node), lambda n: [])
        if any(is_path(t) or isinstance(t, ast.Subscript) and is_path(t.value) for t in targets(node)):
            return True
        if isinstance(node, ast.Assign) and is_path(node.value):  # an alias, then edited under another name
            return True
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and (
                is_path(node.func.value) and node.func.attr in ("insert", "append", "extend", "remove", "pop",
                                                                "clear", "reverse", "sort", "__setitem__")
                or node.func.attr == "addsitedir"):
            return True
        if isinstance(node, ast.ImportFrom) and node.module == "sys" and any(a.name == "path" for a in node.names):
            return True
    return False


def test_no_file_edits_sys_path():
    for edit in ("sys.path.insert(0, 'x')", "sys.path.append(str(ROOT))", "sys.path[:0] = ['x']", "sys.path = []",
                 "sys.path += ['x']", "from sys import path", "p = sys.path", "site.addsitedir('x')"):
        assert edits_sys_path(f"import sys\n{edit}\n"), edit
    assert not edits_sys_path("import sys\nprint([p for p in sys.path if p])\n")  # reading it is no edit
    files = [p for p in ROOT.rglob("*.py") if ".venv" not in p.parts and "build" not in p.parts]
    edits = [str(p.relative_to(ROOT)) for p in files if edits_sys_path(p.read_text())]
    assert not edits, f"run scripts as python -m package.module instead: {edits}"


@pytest.mark.parametrize("task, package", [("pusht", "pymunk"), ("lerobot", "pyarrow")])
def test_a_task_whose_simulator_is_missing_names_its_extra(monkeypatch, task, package):
    real = envs.importlib.import_module

    def without(name):
        if name == f"envs.{envs.MODULES[task]}":
            raise ModuleNotFoundError(f"No module named {package!r}", name=package)
        return real(name)
    monkeypatch.setattr(envs.importlib, "import_module", without)
    with pytest.raises(ModuleNotFoundError, match=rf'--task {task} needs its extra: pip install -e "\.\[{task}\]"'):
        envs.load(task)
    assert envs.load("lasa").name == "lasa"
