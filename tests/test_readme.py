"""The README's example runs as written."""
import pathlib
import re

import torch


def test_readme_example_runs():
    readme = (pathlib.Path(__file__).parent.parent / "README.md").read_text()
    (code,) = re.findall(r"```python\n(.*?)```", readme, re.S)
    namespace = {}
    exec(compile(code, "README.md", "exec"), namespace)
    chunk, loss = namespace["chunk"], namespace["loss"]
    assert torch.isfinite(loss) and chunk.shape == (32, 16, 3)
    assert (chunk.norm(dim=-1) - 1).abs().max() < 1e-5
