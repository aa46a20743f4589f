"""The controller node runs without torch: importing it and building every kind of controller it
serves never imports torch, even when torch is installed (as in the training venv)."""
import subprocess
import sys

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
import tsc_ros.controller as controller
import tsc_ros.rl_controller              # what controller:=rl imports (numpy actor)
for kind in ("fixed", "maxpressure"):
    layout, built = controller.build_controller("corridor.yaml", "int3", kind, "peak")
    assert built.name == kind, built
assert "torch" not in sys.modules
print("ok")
"""


def test_controller_node_and_its_controllers_never_import_torch():
    result = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"
