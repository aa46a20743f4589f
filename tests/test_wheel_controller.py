"""What a roadside computer installs is enough: the project's wheel, installed into a fresh
virtualenv that holds only the controller's runtime dependencies (rclpy, common interfaces,
numpy), runs a controller from a bundle per intersection; a lockstep run against a real sim node
gives exactly the offline metrics of the same controller, scenario and seed."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from rosproc import REPOSITORY_ROOT, start_ros_process, write_bundle
from sim_node.config import DEFAULT_POLICY_DIR, load_config
from trainer.evaluate import EpisodeSpec, run_episode

RUNTIME = ("ros-jazzy-rclpy", "ros-jazzy-common-interfaces", "ros-jazzy-rmw-fastrtps-cpp", "numpy")
DURATION_S = 240
SEED = 2
INSTALL_TIMEOUT_S = 900
EMPTY = "''"        # an empty string parameter on the command line


@pytest.fixture(scope="module")
def roadside_python(tmp_path_factory) -> Path:
    """The Python of a fresh virtualenv with the project's wheel (no dependencies of its own
    pulled in) and the controller's runtime dependencies at the pinned versions."""
    folder = tmp_path_factory.mktemp("roadside")
    # built from a copy: setuptools leaves build/ and *.egg-info in the tree it builds
    source = folder / "source"
    shutil.copytree(REPOSITORY_ROOT, source, ignore=shutil.ignore_patterns(
        ".venv", ".git", "build", "*.egg-info", "__pycache__", "runs", "demo-output"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                    "--wheel-dir", str(folder / "wheels"), str(source)],
                   check=True, capture_output=True, timeout=INSTALL_TIMEOUT_S)
    [wheel] = (folder / "wheels").glob("tsc_ros-*.whl")
    subprocess.run([sys.executable, "-m", "venv", str(folder / "venv")], check=True, timeout=INSTALL_TIMEOUT_S)
    python = folder / "venv" / "bin" / "python"
    pip = [str(python), "-m", "pip", "install", "--quiet", "-c", str(REPOSITORY_ROOT / "constraints.txt")]
    subprocess.run([*pip, *RUNTIME], check=True, capture_output=True, timeout=INSTALL_TIMEOUT_S)
    subprocess.run([*pip, "--no-deps", str(wheel)], check=True, capture_output=True, timeout=INSTALL_TIMEOUT_S)
    return python


def test_the_fresh_virtualenv_holds_no_simulator_torch_or_source_tree(roadside_python, tmp_path):
    probe = ("import importlib.util, tsc_ros\n"
             "print(tsc_ros.__file__)\n"
             "print([m for m in ('sumo', 'sumolib', 'libsumo', 'torch', 'mcap') if importlib.util.find_spec(m)])\n")
    done = subprocess.run([str(roadside_python), "-c", probe], cwd=tmp_path, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    where, found = done.stdout.splitlines()
    assert "site-packages" in where and str(REPOSITORY_ROOT) not in where
    assert found == "[]"


def test_the_wheel_ships_the_configs_the_dds_profile_and_every_policy(roadside_python, tmp_path):
    """A non-editable install finds what a checkout has in params/ (tsc_ros.shipped)."""
    probe = ("import json, os\n"
             "from tsc_ros.shipped import PARAMS_DIR\n"
             "from tsc_ros.ros_environment import FASTDDS_PROFILE\n"
             "print(json.dumps([str(PARAMS_DIR), FASTDDS_PROFILE.is_file(), sorted(os.listdir(PARAMS_DIR)),\n"
             "  {p: sorted(os.listdir(PARAMS_DIR / 'policies' / p)) for p in os.listdir(PARAMS_DIR / 'policies')}]))\n")
    done = subprocess.run([str(roadside_python), "-c", probe], cwd=tmp_path, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    where, profile, files, policies = json.loads(done.stdout)
    shipped = REPOSITORY_ROOT / "params"
    assert where.endswith("share/tsc-ros/params") and str(REPOSITORY_ROOT) not in where and profile
    assert files == sorted(p.name for p in shipped.iterdir())
    assert policies == {p.name: ["actor.npz", "manifest.json"] for p in (shipped / "policies").iterdir()}


@pytest.mark.parametrize("controller", ["maxpressure", "rl"])
def test_controllers_from_the_wheel_and_a_bundle_reproduce_the_offline_run(roadside_python, controller, tmp_path,
                                                                           ros_domain_id):
    cfg = load_config("corridor.yaml")
    policy = DEFAULT_POLICY_DIR if controller == "rl" else None
    actuation = ("gap_out", "skip", "presence") if controller == "rl" else ()
    bundle = write_bundle(tmp_path, scenario="offpeak", policy=policy)
    offline = run_episode(EpisodeSpec("corridor.yaml", controller, "offpeak", SEED, DURATION_S,
                                      policy=str(policy) if policy else None, actuation=actuation))
    report = tmp_path / "report.json"
    controllers = [start_ros_process(
        [str(roadside_python), "-m", "tsc_ros.controller", "--bundle", str(bundle), "--intersection", ident,
         "--controller", controller, "--ros-args", "-p", "use_sim_time:=true"],
        name=f"{ident}_controller", log_dir=tmp_path, domain_id=ros_domain_id, cwd=tmp_path) for ident in cfg.ids]
    sim = start_ros_process(
        [sys.executable, "-m", "sim_node", "--ros-args", "-p", "config:=corridor.yaml",
         "-p", f"controller:={controller}", "-p", f"policy:={policy or EMPTY}", "-p", f"actuation:={','.join(actuation) or EMPTY}",
         "-p", "scenario:=offpeak", "-p", f"seed:={SEED}", "-p", f"duration:={DURATION_S}",
         "-p", "mode:=lockstep", "-p", "plan_timeout_s:=20.0", "-p", "handshake_timeout_s:=120.0",
         "-p", "metrics_period_s:=0", "-p", f"report:={report}"],
        name="sim_node", log_dir=tmp_path, domain_id=ros_domain_id)
    try:
        assert sim.wait(600) == 0, sim.describe()
    finally:
        sim.stop()
        codes = [c.stop(timeout_s=30) for c in controllers]
    assert codes == [0] * len(controllers), "\n".join(c.describe() for c in controllers)
    for process in controllers:
        assert "Traceback" not in process.stderr(), process.describe()
    result = json.loads(report.read_text())
    [ros] = result["per_seed"]
    assert ros == offline
    assert offline["decisions"] > 15 and result["missed_decisions"] == 0 and result["rejected_plans"] == {}
