"""What the tests share: the tiny training budget and the project's scripts run as their users type them
(`python SCRIPT ARGS` or `python -m MODULE ARGS` in the repository root). Test files import them:
`from conftest import TINY, run`."""
import pathlib
import subprocess
import sys

import torch

# One torch thread in the test process: a test's numbers and its speed then depend neither on the machine's cores
# nor on other work beside it (torch's threads wait on each other on a busy machine, tens of times slower).
torch.set_num_threads(1)

ROOT = pathlib.Path(__file__).parent.parent
TINY = ["--down-dims", "8", "16", "--time-embed-dim", "8", "--n-groups", "4", "--warmup-steps", "2", "--threads", "1"]
"""train.py options for a network small enough for a test's few steps, on one torch thread"""


def run(*command, check=True, **options):
    """The finished `python *command` (a script and its arguments, or -m MODULE ...) in the repository root;
    with check, a failure raises with both output streams."""
    result = subprocess.run([sys.executable, *command], cwd=ROOT, capture_output=True, text=True, timeout=300,
                            **options)
    if check and result.returncode:
        raise AssertionError(f"{' '.join(command)} failed:\n{result.stdout}\n{result.stderr}")
    return result
