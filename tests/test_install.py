"""The README's install (`pip install -e ".[test]"`, editable): pyproject's [tool.setuptools] lists every module and
package of the checkout, each imports from a folder outside it (in a process whose sys.path and environment do not
hold the checkout), and a policy trained here loads and runs there through `Policy.from_pretrained`."""
import importlib.metadata
import json
import os
import pathlib
import subprocess
import sys
import tomllib

import numpy as np
import torch

import envs
from conftest import ROOT, TINY, run


def top_level_modules():
    """The checkout's modules (every *.py at its root) and packages (every folder at the root with an __init__.py,
    and every such folder inside a package), as dotted names."""
    def packages_in(folder, prefix=""):
        for child in sorted(p for p in folder.iterdir() if (p / "__init__.py").is_file()):
            yield prefix + child.name
            yield from packages_in(child, prefix + child.name + ".")
    return sorted(p.stem for p in ROOT.glob("*.py")), sorted(packages_in(ROOT))


def every_module():
    """Every importable module of the checkout: the top-level ones, the packages and the modules inside them."""
    modules, packages = top_level_modules()
    inside = [f"{package}.{p.stem}" for package in packages for p in (ROOT / package.replace(".", "/")).glob("*.py")
              if p.stem != "__init__"]
    return modules + packages + sorted(inside)


def outside(code, cwd, *args):
    """`python -I -c code *args` in cwd, a folder outside the checkout, without PYTHONPATH: -I (isolated mode) adds
    neither the current folder nor PYTHONPATH to sys.path, so the checkout's modules can come only from the install."""
    environment = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    assert not any(ROOT.resolve() == pathlib.Path(v).resolve() for k, v in environment.items()
                   if k.startswith("PYTHON") and v), "a PYTHON* variable names the checkout"
    result = subprocess.run([sys.executable, "-I", "-c", code, *args], cwd=cwd, env=environment, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, f"{result.stdout}\n{result.stderr}"
    return result.stdout


def test_pyproject_lists_every_module_and_package_of_the_checkout():
    """A new file at the root or a new package, missing from [tool.setuptools], would import in the checkout only."""
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    modules, packages = top_level_modules()
    assert "run_control" in modules and "envs.experts" in packages  # the derivation sees the files it must
    assert sorted(setuptools["py-modules"]) == modules, "pyproject's py-modules differ from the *.py at the root"
    assert sorted(setuptools["packages"]) == packages, "pyproject's packages differ from the folders with __init__.py"


def test_every_module_imports_from_outside_the_checkout(tmp_path):
    assert importlib.metadata.distribution("rmfp").version, 'install first: pip install -e ".[test]"'
    names = every_module()
    assert {"manifolds", "run_control", "envs.experts", "deploy.serve", "deploy.wire", "benchmarks"} <= set(names)
    code = """
import importlib, json, pathlib, sys
root, names = pathlib.Path(sys.argv[1]).resolve(), json.loads(sys.argv[2])
on_path = [p for p in sys.path if pathlib.Path(p or ".").resolve() == root]
found, failed = {}, {}
for name in names:
    try:
        found[name] = str(pathlib.Path(importlib.import_module(name).__file__).resolve().relative_to(root))
    except Exception as error:  # ImportError, or a module that fails at import from elsewhere
        failed[name] = f"{type(error).__name__}: {error}"
print(json.dumps({"on_path": on_path, "found": found, "failed": failed}))
"""
    report = json.loads(outside(code, tmp_path, str(ROOT), json.dumps(names)).splitlines()[-1])
    assert not report["on_path"], f"the checkout is on sys.path: {report['on_path']}"
    assert not report["failed"], f"not importable from outside the checkout after the install: {report['failed']}"
    # and each from its own file of this checkout, not from another copy installed beside it
    expected = {n: n.replace(".", "/") + ("/__init__.py" if (ROOT / n.replace(".", "/")).is_dir() else ".py")
                for n in names}
    assert report["found"] == expected


def test_a_trained_policy_loads_and_runs_from_outside_the_checkout(tmp_path):
    from policy import policy_from_checkpoint
    from checkpoint import load_checkpoint

    run("train.py", "--task", "lasa", "--data", "CShape", *TINY, "--epochs", "1", "--max-steps", "2",
        "--out", str(tmp_path / "run"))
    lasa = envs.load("lasa")
    obs, _ = lasa.training_data(lasa.options(data="CShape"))
    obs = obs[[0, 500, 999]]  # three windows of the demonstrations: (3, To, 3) on S^2
    (tmp_path / "elsewhere").mkdir()
    code = """
import json, pathlib, sys
import numpy as np, torch
import policy
from policy import Policy
p = Policy.from_pretrained(sys.argv[1])
chunk = p(np.array(json.loads(sys.argv[2])), 1, torch.Generator().manual_seed(0))
print(json.dumps({"file": policy.__file__, "chunk": chunk.tolist()}))
"""
    out = json.loads(outside(code, tmp_path / "elsewhere", str(tmp_path / "run"), json.dumps(obs.tolist()))
                     .splitlines()[-1])
    assert out["file"] == str((ROOT / "policy.py").resolve())
    chunk = np.array(out["chunk"])
    assert chunk.shape == (3, lasa.Tp, 3) and np.isfinite(chunk).all()
    np.testing.assert_allclose(np.linalg.norm(chunk, axis=-1), 1.0, atol=1e-5)  # on the sphere
    # the chunk of the trained network: the one this process's policy of that checkpoint draws from the same seed
    # (up to float32 sums in another order: the other process runs torch's default threads)
    here = policy_from_checkpoint(load_checkpoint(tmp_path / "run"))(obs, 1, torch.Generator().manual_seed(0))
    np.testing.assert_allclose(chunk, here, rtol=0, atol=1e-5)
