"""
Where independent jobs run: a local spawn process pool (the default) or Ray tasks (``pip install -e ".[ray]"``), both
behind :class:`concurrent.futures.Executor`, so that the benchmark's scheduler and HiP3's reference-vector jobs wait on
the same futures whichever runs them.
"""

import contextlib
import multiprocessing
import os
import socket
import uuid
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from typing import Any

from sb3_hip3.common.io import write_text_atomically

#: The executors a caller can name: ``"process"`` (local spawn processes) or ``"ray"`` (Ray tasks).
EXECUTORS = ("process", "ray")


def check_executor(executor: str) -> None:
    """Refuse an unknown executor name, and ``"ray"`` when Ray is not installed, before any work starts."""
    if executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {EXECUTORS}, got {executor!r}")
    if executor == "ray":
        _import_ray()


def process_executor(max_workers: int) -> ProcessPoolExecutor:
    """A pool of ``max_workers`` spawned processes (spawn, not fork: torch and fork do not mix)."""
    return ProcessPoolExecutor(max_workers=max_workers, mp_context=multiprocessing.get_context("spawn"))


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as error:
        raise ImportError('Ray is an optional dependency of sb3_hip3: pip install -e ".[ray]"') from error
    return ray


def connect_ray(address: str = "local", num_cpus: int | None = None) -> bool:
    """
    Connect this process to Ray, unless it already is (a ``ray.init`` of the caller's own is kept as it is).

    :param address: ``"local"`` starts a Ray instance on this machine with ``num_cpus`` CPUs (a cluster of this one
        node); anything else joins a running cluster (``"auto"``: the one ``ray start`` made on this node or
        ``RAY_ADDRESS`` names; or ``"<host>:<port>"`` of the head node).
    :param num_cpus: CPUs of a local instance (default: Ray's, all of this machine's); ignored when joining.
    :return: whether this call connected (then the caller disconnects with ``ray.shutdown()`` when it is done).
    """
    ray = _import_ray()
    if ray.is_initialized():
        return False
    if address == "local":
        ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address=address, log_to_driver=False)
    return True


def check_workers_see(folder: str, files: Sequence[str] = ()) -> None:
    """
    Refuse a ``folder`` (and input ``files``) that some node of the Ray cluster does not see at the same path: jobs
    there would write their results where the driver never reads them. Writes a token file in ``folder`` and looks
    for it, and for ``files``, from every live node.

    :raises RuntimeError: naming the nodes and what they do not see.
    """
    ray = _import_ray()
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    os.makedirs(folder, exist_ok=True)
    token = uuid.uuid4().hex
    path = os.path.join(folder, f".sb3_hip3-shared-{token}")
    write_text_atomically(path, token)

    # Defined here, so that Ray sends it to the workers by value: a module-level function would make each worker
    # import sb3_hip3 (torch, SB3: seconds) before it can answer.
    def sees(path: str, token: str, files: Sequence[str]) -> tuple[list[str], str]:
        """What this worker does not see of the token file ``path`` (holding ``token``) and ``files``; its host."""
        try:
            with open(path) as file:
                unseen = [] if file.read() == token else [path]
        except OSError:
            unseen = [path]
        return unseen + [name for name in files if not os.path.exists(name)], socket.gethostname()

    try:
        # No CPU asked: the probe runs at once even on a cluster busy with other work.
        probe = ray.remote(num_cpus=0)(sees)
        nodes = [node["NodeID"] for node in ray.nodes() if node["Alive"]]
        strategies = [NodeAffinitySchedulingStrategy(node, soft=False) for node in nodes]
        answers = ray.get([probe.options(scheduling_strategy=s).remote(path, token, list(files)) for s in strategies])
    finally:
        os.remove(path)
    blind: dict[str, list[str]] = {}
    for unseen, host in answers:
        if unseen:  # two nodes of one host name: what either does not see
            blind[host] = list(dict.fromkeys([*blind.get(host, []), *unseen]))
    if blind:
        missing = "; ".join(f"{host} does not see {', '.join(unseen)}" for host, unseen in sorted(blind.items()))
        raise RuntimeError(
            f"Ray workers cannot reach this run's files ({missing}): every node must see {folder} and the input files "
            "at the same paths (a shared file system such as NFS, mounted alike on every node)"
        )


def _call(fn: Callable[..., Any], args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
    """On a worker: the submitted call."""
    return fn(*args, **kwargs)


class RayExecutor(Executor):
    """
    Each submitted call runs as a Ray task on the connected cluster (:func:`connect_ray` first), asking for
    ``num_cpus`` CPUs and ``num_gpus`` GPUs; a call that raises or whose worker dies is run again ``max_retries``
    times before its future holds the error.

    :param num_cpus: CPUs each task asks for.
    :param num_gpus: GPUs (a fraction allowed) each task asks for.
    :param max_retries: reruns of a failed task.
    """

    def __init__(self, num_cpus: float = 1.0, num_gpus: float = 0.0, max_retries: int = 1) -> None:
        self._ray = _import_ray()
        if not self._ray.is_initialized():
            raise RuntimeError("RayExecutor needs a Ray connection: call connect_ray() first")
        if num_cpus <= 0 or num_gpus < 0 or max_retries < 0:
            raise ValueError(f"Need num_cpus > 0, num_gpus >= 0, max_retries >= 0: got {num_cpus}, {num_gpus}, {max_retries}")
        self.num_cpus, self.num_gpus, self.max_retries = num_cpus, num_gpus, max_retries
        # One remote function that calls what it is given: any callable (a partial too) runs with these resources.
        self._remote_call = self._ray.remote(
            num_cpus=num_cpus, num_gpus=num_gpus, max_retries=max_retries, retry_exceptions=True
        )(_call)
        self._pending: list[Any] = []

    @property
    def capacity(self) -> int:
        """How many of these tasks the cluster runs at once (its CPUs, and GPUs when tasks ask for some), at least 1."""
        resources = self._ray.cluster_resources()
        slots = resources.get("CPU", 0.0) / self.num_cpus
        if self.num_gpus:
            slots = min(slots, resources.get("GPU", 0.0) / self.num_gpus)
        return max(1, int(slots))

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        reference = self._remote_call.remote(fn, args, kwargs)
        self._pending.append(reference)
        return reference.future()

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Wait for the submitted tasks (or cancel those not finished); the Ray connection stays as it was."""
        if cancel_futures:
            for reference in self._pending:
                self._ray.cancel(reference)
        elif wait and self._pending:
            self._ray.wait(self._pending, num_returns=len(self._pending))
        self._pending = []


@contextlib.contextmanager
def ray_executor(
    address: str, num_cpus: int, shared_folder: str, inputs: Sequence[str] = (), num_gpus: float = 0.0
) -> Iterator[RayExecutor]:
    """
    A :class:`RayExecutor` of one-CPU tasks (``num_gpus`` each), each retried once, on the Ray of
    :func:`connect_ray` (``address``, ``num_cpus``), once every node is seen to reach ``shared_folder`` and
    ``inputs`` (:func:`check_workers_see`). A Ray instance this started is shut down after.
    """
    ray = _import_ray()
    connected = connect_ray(address, num_cpus=num_cpus)
    try:
        check_workers_see(shared_folder, inputs)
        with RayExecutor(num_cpus=1.0, num_gpus=num_gpus, max_retries=1) as executor:
            yield executor
    finally:
        if connected:
            ray.shutdown()
