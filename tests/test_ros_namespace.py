"""Two runs side by side on one ROS domain, each in a namespace of its own (REP 135):
`bringup --namespace /corridor_a` and `--namespace /corridor_b`, different controllers, at the
same time. Neither hears the other: each equals its offline run, and a recording of one holds its
own topics only, /clock and /diagnostics remapped into its namespace."""
import pytest

from bringup_helpers import finish, read_report, start_bringup
from msgs_py.bag import Bag
from msgs_py.names import check_namespace, parent_namespace
from trainer.evaluate import EpisodeSpec, run_episode

SEED, DURATION_S = 2, 150


@pytest.mark.unit
def test_namespaces_are_checked_and_an_intersections_node_finds_its_runs():
    assert check_namespace("/") == "/" and check_namespace("/corridor_a/") == "/corridor_a"
    for bad in ("corridor_a", "/9lives", "/a-b", "/a//b", ""):
        with pytest.raises(ValueError, match="--namespace"):
            check_namespace(bad, "--namespace")
    assert parent_namespace("/int3") == "/" and parent_namespace("/corridor_a/int3") == "/corridor_a"


def test_two_namespaced_runs_share_a_domain_and_each_equals_its_offline_run(tmp_path, ros_domain_id):
    runs = {"corridor_a": ("fixed", ()), "corridor_b": ("maxpressure", ("--controllers-per-process", "5"))}
    processes = {}
    for name, (controller, extra) in runs.items():
        folder = tmp_path / name
        folder.mkdir()
        processes[name] = start_bringup(
            folder, ros_domain_id, "--namespace", f"/{name}", "--controller", controller, "--scenario", "offpeak",
            "--seed", str(SEED), "--duration", str(DURATION_S), "--report", str(folder / "report.json"),
            "--record", str(folder / "run.mcap"), *extra, name=f"bringup_{name}")
    for name, process in processes.items():
        assert finish(process) == 0, process.describe()
    for name, (controller, _) in runs.items():
        offline = run_episode(EpisodeSpec("corridor.yaml", controller, "offpeak", SEED, DURATION_S))
        report = read_report(tmp_path / name / "report.json")
        [ros] = report["per_seed"]
        assert ros == offline, name
        assert offline["decisions"] > 15 and report["missed_decisions"] == 0 and report["rejected_plans"] == {}
        bag = Bag(tmp_path / name / "run.mcap")
        assert all(topic.startswith(f"/{name}/") for topic in bag.topics), sorted(bag.topics)
        assert {f"/{name}/clock", f"/{name}/diagnostics", f"/{name}/int3/green_plan"} <= set(bag.topics)
        assert bag.topics[f"/{name}/clock"].count == DURATION_S + 1
        # the other run's plans never reached this one's sim node
        assert "unauthenticated" not in str(report.get("rejected_plans")), report["rejected_plans"]
        assert f"python -m tsc_ros.echo /{name}/int1/green_plan" in processes[name].stdout()
