"""Ray as the distributed engine of training and experiments (the optional `cluster` extra).

Details: docs/internals.md, "Module notes", `trainer/cluster.py`."""
from __future__ import annotations

import contextlib
import ipaddress
import os
import socket
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

BACKENDS = ("local", "ray")
LOOPBACK = "127.0.0.1"
ACTOR_RESTARTS = 3           # a rollout worker whose process dies is restarted this often
TASK_RETRIES = 2             # a task whose process or host dies is run again this often (not on an exception)
CONNECT_TIMEOUT_S = 5.0      # a --ray-address that does not accept a connection within this is refused
LOCAL_OBJECT_STORE_BYTES = 512 * 1024 ** 2   # rollouts return a few MB; Ray's default is 30 % of RAM
# Ray reads these when it is imported and when it starts its processes: a Ray on this machine
# uses 127.0.0.1 as its node address (not the address of the interface with the default route)
# and sends no usage statistics.
LOOPBACK_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}
# While a local Ray starts, its processes inherit these: the dashboard process's cloud-provider
# probe (HTTP to the link-local metadata address and a DNS name) goes to a closed loopback port
# instead; gRPC between Ray's processes (to 127.0.0.1) bypasses the proxy.
_CLOSED = f"http://{LOOPBACK}:9"
NO_OUTSIDE_HTTP = {"http_proxy": _CLOSED, "https_proxy": _CLOSED, "HTTP_PROXY": _CLOSED, "HTTPS_PROXY": _CLOSED,
                   "no_proxy": f"{LOOPBACK},localhost", "NO_PROXY": f"{LOOPBACK},localhost"}


def add_backend_options(ap, ray_does: str) -> None:
    """--backend and --ray-address of a command line; `ray_does`: what --backend ray runs where."""
    ap.add_argument("--backend", choices=BACKENDS, default="local",
                    help=f"local: this machine's worker processes; ray: {ray_does} (docs/cluster.md; default local)")
    ap.add_argument("--ray-address", default=None, metavar="ADDR",
                    help="with --backend ray: join the cluster at ADDR (auto, or the head's HOST:PORT); "
                         "default: start a local Ray with this machine's cores for the run")


def backend_options_error(args) -> str | None:
    """What is wrong with a command line's --backend/--ray-address, or None."""
    if args.ray_address is not None and args.backend != "ray":
        return f"--ray-address {args.ray_address} needs --backend ray"
    return None


class ClusterError(Exception):
    """A Ray backend that cannot be used as asked (the CLIs print it and exit 2)."""


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_address(address: str) -> None:
    """Refuse a --ray-address that is neither `auto` nor HOST:PORT accepting a connection."""
    if address == "auto":
        return
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ClusterError(f"--ray-address {address}: expected HOST:PORT of a Ray head, or auto")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise ClusterError(f"--ray-address {address}: no Ray cluster answers there "
                           f"({exc.strerror or exc})") from None


@contextlib.contextmanager
def _environment(values: dict[str, str]) -> Iterator[None]:
    before = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in before.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


@contextlib.contextmanager
def ray_session(address: str | None = None, num_cpus: int | None = None) -> Iterator[None]:
    """Ray for the duration of a run: joins the cluster at `address`, or starts a local Ray with
    `num_cpus` (default: this machine's cores) and stops it at the end. In a process where Ray
    is already up (a library caller's or a test's), that Ray is used and left running."""
    local = address is None or (address != "auto" and is_loopback(address.rpartition(":")[0]))
    if local:
        os.environ.update(LOOPBACK_ENV)     # before Ray is imported: it reads them at import
    if address is not None:
        check_address(address)
    try:
        import ray
    except ImportError:
        raise ClusterError("--backend ray needs Ray: pip install '.[cluster]'") from None
    if ray.is_initialized():
        yield
        return
    # Ray decides at import whether 127.0.0.1 stays the node address; imported before the
    # environment above was set, it would bind the default route's interface instead
    if local and getattr(ray._private.ray_constants, "ENABLE_RAY_CLUSTER", False):
        raise ClusterError("Ray was imported in this process before trainer.cluster could keep it on loopback "
                           "(set RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 before importing ray)")
    try:
        if address is None:
            with _environment(NO_OUTSIDE_HTTP):
                ray.init(address="local", num_cpus=num_cpus or os.cpu_count(), _node_ip_address=LOOPBACK,
                         include_dashboard=False, object_store_memory=LOCAL_OBJECT_STORE_BYTES,
                         logging_level="warning")
        else:
            ray.init(address=address, _node_ip_address=LOOPBACK if local else None, logging_level="warning")
    except (ConnectionError, ValueError) as exc:
        raise ClusterError(f"--ray-address {address}: {exc}" if address else f"local Ray: {exc}") from None
    try:
        yield
    finally:
        ray.shutdown()


def cluster_cpus() -> int:
    import ray

    return int(ray.cluster_resources().get("CPU", 0))


def require_cpus(needed: int, option: str) -> None:
    """Refuse to wait forever for CPUs the cluster does not have."""
    have = cluster_cpus()
    if needed > have:
        raise ClusterError(f"{option} {needed}: the Ray cluster has {have} CPUs")


def require_path(path: str | Path, what: str) -> None:
    """In a task on a cluster host: the file the task needs must be there (a shared filesystem)."""
    if not Path(path).exists():
        raise FileNotFoundError(f"{what} {path} does not exist on host {socket.gethostname()}: every host needs "
                                f"the project and the run directory at the same path (docs/cluster.md)")


# ---------------------------------------------------------------------------------------------
# Rollout workers as actors
# ---------------------------------------------------------------------------------------------

class RolloutActor:
    """One rollout worker: trainer.train's worker state (its own SUMO) in an actor process."""

    def __init__(self, init: Callable, init_args: tuple) -> None:
        config = getattr(init_args[0], "config", "")
        if Path(config).is_absolute():           # a bare name is a shipped config (params/)
            require_path(config, "config")
        init(*init_args)

    def pid(self) -> int:
        return os.getpid()

    def run(self, fn: Callable, task):
        return fn(task)


class RayRollouts:
    """`--backend ray`: `workers` actors built by `init(*init_args)` (trainer.train._init_worker);
    `map(fn, tasks)` runs fn(task) on the next free actor and returns the results in task order,
    like the local pool's map. Needs a Ray session (ray_session)."""

    def __init__(self, workers: int, init: Callable, init_args: tuple) -> None:
        import ray
        from ray.util import ActorPool

        require_cpus(workers, "--workers")
        actor = ray.remote(num_cpus=1, max_restarts=ACTOR_RESTARTS, max_task_retries=ACTOR_RESTARTS)(RolloutActor)
        self.actors = [actor.remote(init, init_args) for _ in range(workers)]
        self.pids()          # every worker has built its simulation before the first episode
        self._pool = ActorPool(self.actors)

    def pids(self) -> list[int]:
        """The actors' process ids (a restarted actor has a new one)."""
        import ray

        return ray.get([a.pid.remote() for a in self.actors])

    def map(self, fn: Callable, tasks: Sequence, chunksize: int = 1) -> list:
        return list(self._pool.map(lambda actor, task: actor.run.remote(fn, task), list(tasks)))

    def __enter__(self) -> RayRollouts:
        return self

    def __exit__(self, *exc) -> None:
        import ray

        for a in self.actors:
            ray.kill(a, no_restart=True)


# ---------------------------------------------------------------------------------------------
# Tasks
# ---------------------------------------------------------------------------------------------

def _call(fn: Callable, args: tuple, *_after):
    return fn(*args)


def run_tasks(calls: Sequence[tuple[Callable, tuple, list[int]]], num_cpus: int,
              on_result: Callable[[int, object], object] | None = None) -> None:
    """Run each (fn, args, after) as a Ray task of `num_cpus` CPUs once the calls whose indices
    are in `after` have finished (their results are not passed on), as many at once as the
    cluster's CPUs allow; `on_result(index, fn(*args))` as each one finishes. A call whose
    process dies runs again (TASK_RETRIES); one that raises raises its exception here (the
    tasks still running are cancelled with the session)."""
    import ray

    require_cpus(num_cpus, "--workers")
    remote = ray.remote(num_cpus=num_cpus, max_retries=TASK_RETRIES)(_call)
    refs: list = []
    for fn, args, after in calls:
        refs.append(remote.options(name=fn.__name__).remote(fn, args, *[refs[k] for k in after]))
    index = {ref: k for k, ref in enumerate(refs)}
    pending = list(refs)
    while pending:
        [done], pending = ray.wait(pending, num_returns=1)
        result = ray.get(done)
        if on_result is not None:
            on_result(index[done], result)
