"""`python -m efiln.service.warm`: each part compiles its own loops and not the other's; an unknown part is
refused."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# In a fresh process: which loops a part's warm left compiled (a dispatcher has signatures once it has
# compiled, or loaded from the cache, a call's types).
# The network's loops: the stacked one for both dtypes (the float32 first guess, the float64 head), and past
# its rows the activations' own (float32's rational form; float64's exp form where numpy's is not served).
PROBE = """
import json, sys
from efiln import activations, network
from efiln.kernels import answers
from efiln.tracking import compiled
from efiln.service.registry import Registry
Registry.scan(sys.argv[1], "efiln").warm(tuple(sys.argv[2:]))
networks = [len(network._tanh_mlp_rows.signatures) == 2, bool(activations._rational_tanh_into.signatures)]
networks.append("d" in activations.SIMD_TANH or bool(activations.exp_tanh_into.signatures))
print(json.dumps({
    "solver": bool(answers._root_answers.signatures) and all(networks),
    "tracking": bool(compiled.imm_run.signatures),
}))
"""


@pytest.mark.parametrize("part", ["solver", "tracking"])
def test_each_part_compiles_its_own_loops_and_not_the_others(part):
    run = subprocess.run(
        [sys.executable, "-c", PROBE, str(ROOT / "models"), part], capture_output=True, text=True, cwd=ROOT
    )
    assert run.returncode == 0, run.stderr[-3000:]
    other = {"solver": "tracking", "tracking": "solver"}[part]
    assert json.loads(run.stdout) == {part: True, other: False}


def test_the_command_refuses_an_unknown_part():
    run = subprocess.run([sys.executable, "-m", "efiln.service.warm", "--part", "gpu"], capture_output=True, text=True)
    assert run.returncode == 2 and "invalid choice" in run.stderr
