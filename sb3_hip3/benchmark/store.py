"""
Where a benchmark keeps its files, and which of its jobs are finished with the settings of this checkout: ``done.json``
per job (the records and the settings hash), shared artifacts per (dataset, seed), results found in the preset's
other results folders.
"""

import hashlib
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import Any

from sb3_hip3.benchmark.protocol import ABLATIONS, DATASET_FREE_METHODS, Job
from sb3_hip3.benchmark.settings import ONLINE_ONLY_KEYS, job_settings, settings_hash
from sb3_hip3.common.families import env_family
from sb3_hip3.common.io import write_text_atomically
from sb3_hip3.data import DATASET_KINDS


def results_folder(out_dir: str, preset: str, ablation: str | None = None) -> str:
    """The results folder of ``preset``'s grid (``<out>/<preset>``) or of one of its ablations (``<preset>-ablation-<a>``)."""
    return os.path.join(out_dir, preset if ablation is None else f"{preset}-ablation-{ablation}")


@dataclass
class Layout:
    """Where a benchmark of preset ``preset`` keeps its files, all under ``root`` (``<out>/<preset>``)."""

    root: str
    data_dir: str | None
    preset: str = "mini"
    #: The folder holding this preset's grid (``<preset>``) and ablations (``<preset>-ablation-<a>``): an online job
    #: finished in one of them with the same settings as a job here is that job's result (``K=3`` of the K ablation
    #: is the grid's HiP3 when the preset's K is 3). None: look nowhere else.
    results_root: str | None = None

    def sibling_roots(self) -> list[tuple[str, str | None]]:
        """The other results folders of this preset under ``results_root``, each with its ablation (None: the grid)."""
        if self.results_root is None:
            return []
        ablations: list[str | None] = [None, *ABLATIONS]
        roots = [(results_folder(self.results_root, self.preset, ablation), ablation) for ablation in ablations]
        here = os.path.abspath(self.root)
        return [(root, ablation) for root, ablation in roots if os.path.abspath(root) != here and os.path.isdir(root)]

    def other_roots(self) -> list[str]:
        """Every other results folder under ``results_root``, of any preset: those holding a ``jobs`` folder."""
        if self.results_root is None or not os.path.isdir(self.results_root):
            return []
        here = os.path.abspath(self.root)
        roots = (os.path.join(self.results_root, name) for name in sorted(os.listdir(self.results_root)))
        return [root for root in roots if os.path.abspath(root) != here and os.path.isdir(os.path.join(root, "jobs"))]

    def dataset_path(self, env_id: str, kind: str) -> str:
        name = f"{env_family(env_id)}-{kind}.npz"
        if self.data_dir is not None and os.path.exists(os.path.join(self.data_dir, name)):
            return os.path.join(self.data_dir, name)
        return os.path.join(self.root, "datasets", name)

    def artifacts(self, env_id: str, kind: str, seed: int) -> str:
        return os.path.join(self.root, "artifacts", f"{env_family(env_id)}-{kind}", f"seed{seed}")

    def ensemble_path(self, env_id: str, kind: str, seed: int) -> str:
        return os.path.join(self.artifacts(env_id, kind, seed), "ensemble.pt")

    def offline_dir(self, job: Job) -> str:
        """The offline artifacts of ``job``'s method, keyed by the offline settings (shared by its online jobs)."""
        overrides = tuple((key, value) for key, value in job.overrides if key not in ONLINE_ONLY_KEYS)
        offline_job = Job("offline", job.method, job.env_id, job.dataset, job.seed, overrides=overrides)
        key = settings_hash(offline_job, self.preset)[:8]
        return os.path.join(self.artifacts(job.env_id, job.dataset, job.seed), f"{job.method}-{key}")

    def job_dir(self, job: Job) -> str:
        return os.path.join(self.root, "jobs", job.name)


#: Methods whose online jobs read a pool their offline job built, and whose offline records (the pool table) name it.
POOL_METHODS = ("hip3", "ls_pool")


def _read_done(path: str) -> dict[str, Any] | None:
    """A ``done.json``'s content, or None where it is missing or unreadable."""
    if not os.path.exists(path):
        return None
    with open(path) as file:
        try:
            return json.load(file)
        except json.JSONDecodeError:
            return None


def pool_digest(job: Job, layout: Layout) -> str | None:
    """
    SHA-1 of the records of the current offline job here whose pool the online ``job`` reads (the folder
    :meth:`Layout.offline_dir` names), or None: not a :data:`POOL_METHODS` online job, or no such result here.

    An online result depends on its pool as well as on its settings, and a pool rebuilt with the same settings on
    another machine can be another pool (mini HalfCheetah random, session 26): each online ``done.json`` records the
    digest of the pool it ran on (``pool_digest``), a copy keeps its twin's.
    """
    if job.kind != "online" or job.method not in POOL_METHODS:
        return None
    pool_dir = layout.offline_dir(job)
    for result in finished_results(layout, "offline"):
        offline = _job_of(result)
        same_run = (offline.method, offline.env_id, offline.dataset, offline.seed) == (
            job.method, job.env_id, job.dataset, job.seed
        )  # fmt: skip
        if same_run and layout.offline_dir(offline) == pool_dir:
            return hashlib.sha1(json.dumps(result.get("records", []), sort_keys=True).encode()).hexdigest()
    return None


def _same_pool(recorded: dict[str, Any], current: str | None) -> bool:
    """Whether a result made on the pool of digest ``recorded["pool_digest"]`` read the pool of digest ``current``."""
    made_on = recorded.get("pool_digest")
    return made_on is None or current is None or made_on == current


def has_current_result(job: Job, layout: Layout) -> bool:
    """
    Whether the job left ``done.json`` with the settings hash it would run with now and, for an online job that
    recorded its pool's digest, on the pool its offline result here now names: its records are reportable.
    """
    result = _read_done(os.path.join(layout.job_dir(job), "done.json"))
    if result is None or result.get("settings_hash") != settings_hash(job, layout.preset):
        return False
    return _same_pool(result, pool_digest(job, layout))


def is_done(job: Job, layout: Layout) -> bool:
    """
    A job is done when it has a current result (:func:`has_current_result`) and, for the jobs that make shared
    artifacts, the artifact is still there (results folders are committed without their large artifacts: a later run
    rebuilds those it needs).
    """
    if not has_current_result(job, layout):
        return False
    if job.kind == "dataset":
        return os.path.exists(layout.dataset_path(job.env_id, job.dataset))
    if job.kind == "ensemble":
        return os.path.exists(layout.ensemble_path(job.env_id, job.dataset, job.seed))
    if job.kind == "offline":
        artifact = "mopo.zip" if job.method == "mopo_mbpo" else "pool.zip"
        return os.path.exists(os.path.join(layout.offline_dir(job), artifact))
    return True


def write_json(path: str, content: Any) -> None:
    """Write ``content`` as indented JSON to ``path``, atomically."""
    write_text_atomically(path, json.dumps(content, indent=2))


def finished_twin(job: Job, layout: Layout) -> tuple[Job, str] | None:
    """
    A finished online job that computed what ``job`` would, and where its folder is, if any: for a
    :data:`DATASET_FREE_METHODS` method the same job of another dataset; then the job of the grid or of an ablation
    variant of :meth:`Layout.sibling_roots` whose settings are ``job``'s (measured: the mini K ablation's ``K=3``
    reproduced the grid's HiP3 runs bit for bit) and which ran on the pool this folder's offline result names, where
    both are known (:func:`pool_digest`).
    """
    if job.kind != "online":
        return None
    if job.method in DATASET_FREE_METHODS:
        twins = (replace(job, dataset=kind) for kind in DATASET_KINDS if kind != job.dataset)
        twin = next((twin for twin in twins if is_done(twin, layout)), None)
        if twin is not None:
            return twin, layout.job_dir(twin)
    computes = _without_identity(job_settings(job, layout.preset))
    pool = pool_digest(job, layout)
    for root, ablation in layout.sibling_roots():
        sibling = Layout(root, layout.data_dir, layout.preset)
        named = {"": {}} if ablation is None else ABLATIONS[ablation]
        for variant, overrides in named.items():
            twin = replace(job, variant=variant, overrides=tuple(sorted(overrides.items())))
            if _without_identity(job_settings(twin, layout.preset)) != computes or not is_done(twin, sibling):
                continue
            # Made on another pool than the one this folder's offline result names: another run.
            if _same_pool(_read_done(os.path.join(sibling.job_dir(twin), "done.json")) or {}, pool):
                return twin, sibling.job_dir(twin)
    return None


def finished_ensemble_twin(job: Job, layout: Layout, dataset_sha256: str) -> tuple[str, list[dict[str, Any]]] | None:
    """
    The ``ensemble.pt`` and the records of a finished ensemble job of another results folder under
    ``layout.results_root`` (any preset's grid or ablation, :meth:`Layout.other_roots`) with ``job``'s settings hash,
    fitted to the same data (its record's ``dataset_sha256``), if its model is still there. An ensemble's settings are
    only the model's and the fit's, so an ablation takes its grid's models and ``midi`` takes ``mini``'s where they
    read the same dataset file.
    """
    expected = settings_hash(job, layout.preset)
    for root in layout.other_roots():
        other = Layout(root, layout.data_dir, layout.preset)
        path = os.path.join(other.job_dir(job), "done.json")
        artifact = other.ensemble_path(job.env_id, job.dataset, job.seed)
        result = _read_done(path)
        if result is None or not os.path.exists(artifact):
            continue
        records = result.get("records") or [{}]
        if result.get("settings_hash") == expected and records[0].get("dataset_sha256") == dataset_sha256:
            return artifact, result["records"]
    return None


def grid_results_as_variant(layout: Layout, variant: str, overrides: dict[str, Any]) -> Iterator[dict[str, Any]]:
    """
    The grid's finished online results that compute what this ablation folder's ``variant`` (with ``overrides``)
    would: the grid's jobs whose settings are the variant's, as an ablation's default variant's are. Nothing when
    the layout names no ``results_root`` or its preset has no grid folder there.
    """
    if layout.results_root is None:
        return
    grid = Layout(results_folder(layout.results_root, layout.preset, None), layout.data_dir, layout.preset)
    if os.path.abspath(grid.root) == os.path.abspath(layout.root):
        return
    for result in finished_results(grid, "online"):
        job = _job_of(result)
        twin = replace(job, variant=variant, overrides=tuple(sorted(overrides.items())))
        if not job.variant and _without_identity(job_settings(twin, layout.preset)) == _without_identity(
            job_settings(job, layout.preset)
        ):
            yield result


def _without_identity(settings: dict[str, Any]) -> dict[str, Any]:
    """A job's settings less its name (the variant's label and overrides): what it computes."""
    return {key: value for key, value in settings.items() if key != "job"}


def finished_results(layout: Layout, kind: str) -> Iterator[dict[str, Any]]:
    """The ``done.json`` of every finished job of ``kind`` run with this checkout's settings, by job name."""
    jobs_dir = os.path.join(layout.root, "jobs")
    for name in sorted(os.listdir(jobs_dir)) if os.path.isdir(jobs_dir) else []:
        done = os.path.join(jobs_dir, name, "done.json")
        if not os.path.exists(done):
            continue
        with open(done) as file:
            result = json.load(file)
        # Results of other settings (an older revision, an edited YAML) stay on disk but out of the report; an
        # offline job's records (its pool table) stay reportable when its artifact was not committed.
        if result["job"]["kind"] == kind and has_current_result(_job_of(result), layout):
            yield result


def _job_of(result: dict[str, Any]) -> Job:
    """The job a ``done.json`` records (its overrides back to the tuple of pairs a job holds)."""
    job = result["job"]
    return Job(**{**job, "overrides": tuple((key, value) for key, value in job["overrides"])})
