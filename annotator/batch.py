"""Many pairs on Ray: one task per pair, on this machine (the default) or an existing cluster.

Each task runs exactly what the single-pair command runs (``annotate pair``, ``annotate predict``,
``annotate synth``) and writes its own folder; a task that fails is reported with its error and
does not stop the others; a pair whose folder already holds a finished result for the same
inputs is skipped, so a rerun after a crash or a killed worker redoes only what is missing.
Ray is imported here only, inside the functions: the single-pair commands never need it.
"""

from __future__ import annotations

import atexit
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from annotator.errors import CACHE_ERRORS, InputError, Terminated
from annotator.signals import COLMAP_QUIET_LOG_LEVEL, Deferred, kept_sigterm

@dataclass
class Task:
    """One unit of batch work: ``run(**kwargs)`` returns a JSON-ready summary."""

    name: str
    run: Callable[..., dict]
    kwargs: dict = field(default_factory=dict)


@dataclass
class Outcome:
    name: str
    status: str  # "done", "skipped" (finished before), "failed", "interrupted" (Ctrl-C or SIGTERM)
    seconds: float = 0.0
    summary: dict | None = None
    error: str | None = None


def start_ray(address: str | None) -> None:
    """Connect to ``address`` (``auto`` or ``ray://host:port``) or start Ray on this machine (all its CPUs), its
    session folders (world-writable) inside a private temporary folder (mode 0700, removed at exit). Our SIGTERM
    handling is kept (``ray.init`` installs its own)."""
    try:
        import ray
    except ImportError:
        raise InputError("the batch commands need Ray: pip install 'ray>=2.9' (or pip install -e '.[batch]')") from None
    if ray.is_initialized():
        return
    settings = {"logging_level": "ERROR", "log_to_driver": True, "include_dashboard": False}
    with kept_sigterm():
        if address:
            try:
                ray.init(address=address, **settings)
            except ConnectionError as e:
                raise InputError(f"--address {address}: cannot reach the Ray cluster ({e}); start it with 'ray start "
                                 "--head' or check the address") from None
            except ValueError as e:
                if "ray[client]" not in str(e):
                    raise
                raise InputError(f"--address {address}: a ray:// address needs Ray's client: pip install "
                                 "'ray[client]' (or use --address auto on a machine of the cluster)") from None
        else:
            base = tempfile.gettempdir()  # Ray's socket paths, ~65 bytes below its folder, must stay < 108 bytes
            private = tempfile.mkdtemp(prefix="vscd-ray-", dir=base if len(base) <= 16 else "/tmp")  # mode 0700
            atexit.register(_remove_session, private)
            ray.init(_temp_dir=os.path.join(private, "r"), **settings)  # Ray makes its own folder 0777


def _remove_session(folder: str) -> None:
    """At exit: stop Ray, then remove its session folder (its processes may write logs there while they stop)."""
    import ray

    ray.shutdown()
    for _ in range(50):
        shutil.rmtree(folder, ignore_errors=True)
        if not os.path.exists(folder):
            return
        time.sleep(0.1)


class Interrupted(BaseException):
    """Ctrl-C or SIGTERM during a batch: the outcomes so far (the unfinished ones "interrupted") and the signal's
    exception, for the command to write its table before it stops."""

    def __init__(self, outcomes: list[Outcome], cause: BaseException):
        super().__init__("interrupted")
        self.outcomes, self.cause = outcomes, cause


def _call(run: Callable[..., dict], kwargs: dict) -> dict:
    """What a Ray worker runs: one task, its failure turned into a value (so it never stops the others).
    OpenCV and torch get the task's CPUs (Ray sets OMP_NUM_THREADS; the ONNX sessions read it too)."""
    import cv2
    import torch

    threads = int(os.environ.get("OMP_NUM_THREADS", "0") or 0)
    if threads:
        cv2.setNumThreads(threads)
        torch.set_num_threads(threads)
    t0 = time.perf_counter()
    try:
        return {"summary": run(**kwargs), "seconds": time.perf_counter() - t0}
    except Exception as e:  # reported per task; the batch goes on
        text = str(e).splitlines()[0] if str(e) else type(e).__name__
        return {"error": f"{type(e).__name__}: {text}" if not isinstance(e, InputError) else text,
                "seconds": time.perf_counter() - t0}


def run(tasks: Iterable[Task], workers: int, desc: str, progress: bool = True) -> list[Outcome]:
    """Run ``tasks`` as Ray tasks, at most ``workers`` at once, sharing the CPUs Ray has between them (one
    worker on this machine gets all its cores); outcomes in the tasks' order."""
    import ray

    tasks = list(tasks)
    cpus = max(1, int(ray.cluster_resources().get("CPU", 1) // workers))
    remote = ray.remote(num_cpus=cpus, max_retries=1)(_call)  # a crashed worker is retried once
    pending, outcomes, queue = {}, {}, list(range(len(tasks)))
    bar = tqdm(total=len(tasks), desc=desc, unit="pair", disable=not progress)
    try:
        with Deferred() as interrupts:
            while queue or pending:
                while queue and len(pending) < workers:
                    i = queue.pop(0)
                    pending[remote.remote(tasks[i].run, tasks[i].kwargs)] = i
                ready = []
                while not ready:
                    interrupts.check()
                    ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
                i = pending.pop(ready[0])
                try:
                    res = ray.get(ready[0])
                except ray.exceptions.RayError as e:  # the worker died twice (killed, out of memory)
                    res = {"error": f"its worker died: {str(e).splitlines()[0]}", "seconds": 0.0}
                outcomes[i] = Outcome(tasks[i].name, "failed" if "error" in res else "done",
                                      round(res["seconds"], 1), res.get("summary"), res.get("error"))
                bar.set_postfix_str(f"{tasks[i].name} {outcomes[i].status}")
                bar.update()
    except (KeyboardInterrupt, Terminated) as e:
        for ref in pending:  # end the workers: a killed task leaves only its temporaries, cleared on a rerun
            ray.cancel(ref, force=True)
        raise Interrupted([outcomes.get(i, Outcome(t.name, "interrupted")) for i, t in enumerate(tasks)], e) from None
    finally:
        bar.close()
    return [outcomes[i] for i in range(len(tasks))]


def finished(folder: Path, key: str) -> dict | None:
    """The summary of a finished ``annotate pair`` run in ``folder`` for the inputs ``key``, else None
    (its summary.json is written last, so a crashed or interrupted run is never taken as finished)."""
    from pipelines.pair.pipeline import SUMMARY

    try:
        summary = json.loads((Path(folder) / SUMMARY).read_text())
    except CACHE_ERRORS:
        return None
    return summary if isinstance(summary, dict) and summary.get("inputs_key") == key else None


# --- the three batch jobs -----------------------------------------------------------------------------------------


def _label_pair(job, out: str, force: bool) -> dict:
    from pipelines.pair import pipeline

    os.environ.setdefault("GLOG_minloglevel", str(COLMAP_QUIET_LOG_LEVEL))
    return pipeline.main(job.conf, job.inputs, Path(out), progress=False, force=force).summary


def pair(jobs: dict, out: Path, workers: int, progress: bool = True, force: bool = False) -> list[Outcome]:
    """Label every pair (``jobs``: name → ``pipelines.pair.pipeline.Job``) into ``out/<name>`` (``force``: also
    where that folder holds files 'annotate pair' did not write)."""
    outcomes, tasks = {}, []
    for name, job in jobs.items():
        done = finished(out / name, job.key())
        if done is not None:
            outcomes[name] = Outcome(name, "skipped", 0.0, done)
        else:
            tasks.append(Task(name, _label_pair, {"job": job, "out": str(out / name), "force": force}))
    try:
        done = run(tasks, workers, "label pairs", progress)
    except Interrupted as e:
        outcomes.update((o.name, o) for o in e.outcomes)
        raise Interrupted([outcomes[name] for name in jobs], e.cause) from None
    outcomes.update((o.name, o) for o in done)
    return [outcomes[name] for name in jobs]


def _predict_pair(conf: dict, ref: str, query: str, out: str, model: str) -> dict:
    from vscd_model import predict

    res = predict.main(conf, Path(ref), Path(query), Path(out), model, progress=False)
    return {"frames": len(res["frames"]), "frames_with_change": sum(f["changed_share"] > 0 for f in res["frames"])}


def recordings_of(labelled: dict[str, Path], roots: list[Path] = ()) -> dict[str, tuple[Path, Path]]:
    """name → (reference, query) of every labelled pair (``labelled``: name → its labels/ folder), as its labels.json
    names them (``LabelSet.recording``: only beside the labels or under ``roots``; checked by fingerprint)."""
    from annotator.io.labels import LabelSet

    found = {}
    for name, labels in labelled.items():
        label_set = LabelSet.open(labels)
        if not label_set.index.get("reference"):
            raise InputError(f"{labels}: labelled without a reference recording; VSCDNet needs one (rerun the pair "
                             "with --ref, or leave it out of the set)")
        found[name] = (label_set.recording("reference", roots=roots), label_set.recording("query", roots=roots))
    return found


def predict(conf: dict, recordings: dict[str, tuple[Path, Path]], pred: Path, model: str, workers: int,
            progress: bool = True) -> list[Outcome]:
    """VSCDNet's predictions for every pair (``recordings``: name → (reference, query), see ``recordings_of``) into
    ``pred/<name>``."""
    tasks = [Task(name, _predict_pair, {"conf": conf, "ref": str(ref), "query": str(query), "out": str(pred / name),
                                        "model": str(model)}) for name, (ref, query) in recordings.items()]
    return run(tasks, workers, "predict pairs", progress)


def _synth_pair(conf: dict, out: str, seed: int, index: int, force: bool) -> dict:
    from annotator.io.pairs import read_meta
    from annotator.synth import generate

    final = generate.generate_one(conf, Path(out), seed, index, force)
    return {"pair": str(final), "changes": read_meta(final)["changes"]}


def synth(conf: dict, out: Path, pairs: int, seed: int, workers: int, force: bool = False,
          progress: bool = True) -> list[Outcome]:
    """``pairs`` generated pairs under ``out`` exactly as ``annotate synth`` makes them (pair i from (seed, i))."""
    from annotator.synth import generate

    generate.check_pair_folders(conf, out, pairs, seed, force)  # refuses a foreign folder before any work
    tasks = [Task(f"pair_{i:04d}", _synth_pair, {"conf": conf, "out": str(out), "seed": seed, "index": i,
                                                  "force": force}) for i in range(pairs)]
    return run(tasks, workers, "generate pairs", progress)


def table(outcomes: list[Outcome], columns: dict[str, Callable[[dict], str]]) -> str:
    """One line per pair: its status, its time, ``columns`` of its summary, or its error."""
    head = f"{'pair':28s} {'status':8s} {'time':>7s}  " + "  ".join(f"{c:>9s}" for c in columns)
    lines = [head]
    for o in outcomes:
        cells = "  ".join(f"{fn(o.summary):>9s}" for fn in columns.values()) if o.summary else ""
        lines.append(f"{o.name[:28]:28s} {o.status:8s} {o.seconds:6.1f}s  " + (cells if o.status != "failed"
                                                                              else f"error: {o.error}"))
    counts = {s: sum(o.status == s for o in outcomes) for s in ("done", "skipped", "failed", "interrupted")}
    lines.append(f"{len(outcomes)} pair(s): {counts['done']} done, {counts['skipped']} already finished (skipped), "
                 f"{counts['failed']} failed" + (f", {counts['interrupted']} interrupted" if counts["interrupted"]
                                                 else "")
                 + (" — fix them and rerun: finished pairs are skipped" if counts["failed"] else
                    " — rerun to finish: finished pairs are skipped" if counts["interrupted"] else ""))
    return "\n".join(lines)
