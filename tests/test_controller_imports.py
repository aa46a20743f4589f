"""The controller node runs without torch: importing it and building every kind of controller it
serves from a bundle never imports torch, even when torch is installed (as in the training venv)."""
import subprocess
import sys

from rosproc import write_bundle
from sim_node.config import DEFAULT_POLICY_DIR

# Runs in a fresh interpreter: any attempt to import torch fails loudly, and at the end torch
# must not be in sys.modules.
PROBE = """
import sys

class NoTorch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError(f"tsc_ros.controller must not import {name}")
        return None

sys.meta_path.insert(0, NoTorch())
import tsc_ros.controller
from tsc_ros.bundle import build_controller, read_bundle
bundle = read_bundle(sys.argv[1])
for kind in ("fixed", "maxpressure", "rl"):
    layout, built = build_controller(bundle, "int3", kind)
    assert built.name == kind, built
assert "torch" not in sys.modules
print("ok")
"""


def test_controller_node_and_its_controllers_never_import_torch(tmp_path):
    bundle = write_bundle(tmp_path, policy=DEFAULT_POLICY_DIR)
    result = subprocess.run([sys.executable, "-c", PROBE, str(bundle)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"


def test_the_simulator_outside_a_field_run_needs_no_snmp():
    """The field path's SNMP (the `field` extra) is imported by a field run only: the sim node,
    bringup and the evaluator of a plain install (`[sim]`) start without pysnmp."""
    probe = ("import sys\n"
             "import sim_node.node, sim_node.bringup, trainer.evaluate\n"
             "print(sorted(m for m in sys.modules if m.split('.')[0] in ('pysnmp', 'pyasn1')))\n")
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"
