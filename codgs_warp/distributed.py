"""The zoo, the bench's sweeps and batches of captures as units of work, run on a local pool or as Ray tasks.

A *unit* is what one process computes alone and returns as a JSON row:

* a zoo scene x a preset (:func:`zoo_units`; the zoo's per-scene job, :func:`codgs_warp.zoo.scene_job`, with one
  preset);
* a row of the bench (:func:`sweep_units`): the baselines' run first, then every preset, swept knob and encoder variant
  against the baselines' static and oracle series (:func:`codgs_warp.benchmark.bench_config_unit`);
* a capture x a preset (:func:`capture_units`): the stream of one capture into an output folder of its own.

:func:`run_units` runs them: in this process (``jobs=1``), on a pool of ``jobs`` spawned processes, or as Ray tasks
(``ray=""`` starts a local Ray, ``ray="HOST:PORT"`` joins a cluster). A Ray task asks for one GPU on a CUDA device,
one CPU otherwise. Units take names and paths only: datasets are opened (or generated into the cache, once) where the
unit runs; what several units share (the sweep's baseline series) goes through Ray's object store once. At most one
unit per slot is in flight (a slot: a pool process, a CPU or GPU of the cluster), longest first; the time from a
unit's submission to its result less its time inside the worker is its *overhead* (process start-up included).

Faults: a unit that raises, or whose worker dies, is reported by name with its error (Ray tasks are not retried);
the others finish; the gathered JSON lists the missing units (``missing``) and is ``complete`` only without any.
A rerun with the same JSON (or output folder) skips the units already written, keyed by scene (or capture), preset
(or row) and the package's git commit.

On the CPU device the rows are the same whichever way they run (kernels, decoders and the encoder are deterministic
on any thread count); only the timings differ (:func:`quality_rows` drops them for a comparison).
"""

from __future__ import annotations

import importlib.util
import json
import math
import multiprocessing
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor
from concurrent.futures import wait as wait_futures
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Callable, Sequence

from .baselines import BASELINE_REGISTRY
from .benchmark import bench_baselines_unit, bench_config_unit, bench_plan
from .config import UpdateConfig
from .io import open_dataset
from .outputs import write_frames_csv, write_json
from .results import run_info
from .stream import StreamController
from .synth.cache import synthetic_dataset
from .viz import plot_gop, save_figure
from .zoo import scene_cost, scene_job, zoo_header, zoo_jobs, zoo_reference, zoo_rule, zoo_scene, zoo_summary

__all__ = [
    "Unit",
    "Outcome",
    "RAY_PIN",
    "ray_available",
    "run_units",
    "zoo_units",
    "gather_zoo",
    "run_zoo_units",
    "sweep_units",
    "gather_sweep",
    "run_sweep_units",
    "capture_units",
    "run_capture",
    "run_batch",
    "format_batch_table",
    "quality_rows",
    "TIMING_KEYS",
    "PID_FOLDER_ENV",
    "unit_file_name",
]

RAY_PIN = "ray==2.61.0"
"""The Ray release the runner is tested against (the ``ray`` extra of pyproject.toml)."""

PID_FOLDER_ENV = "CODGS_WARP_UNIT_PIDS"
"""When this environment variable names a folder, every unit writes ``<unit name>.pid`` there as it starts (the
process it runs in: how the fault test finds the worker to kill)."""

TIMING_KEYS = frozenset(
    {
        "ms",
        "ms_p10_p90",
        "end_to_end_ms",
        "loop_ms",
        "loop_ms_p10_p90",
        "decode_wait_ms",
        "throughput_fps",
        "wall_s",
        "dataset_s",
        "warmup_ms",
    }
)
"""Keys of a row (or a scene entry) that are times: they differ from run to run; everything else does not on the CPU."""


@dataclass(frozen=True)
class Unit:
    """One unit of work: a name that reports it, the function that computes it and its keyword arguments."""

    name: str
    """What progress and errors call it, e.g. ``dome8 x medium``."""
    kind: str
    """The function: a key of :data:`UNIT_FUNCTIONS`."""
    kwargs: dict[str, Any]
    """Its arguments: names, paths and small values only (no dataset)."""
    key: tuple = ()
    """What a rerun recognises it by (with the commit): (scene, preset), (scene, row label), (capture, preset)."""
    after: str | None = None
    """The unit it waits for; that unit's ``share`` is passed as the keyword ``share``."""
    requires: bool = False
    """Fail without running when :attr:`after` failed (otherwise run anyway, with ``share=None``)."""
    cost: float = 1.0
    """Relative run time: the longest units start first."""


@dataclass
class Outcome:
    """What became of a unit: its result, or its error."""

    unit: Unit
    result: Any = None
    error: str | None = None
    task_s: float | None = None
    """Seconds inside the worker."""
    seen_s: float | None = None
    """Seconds from its submission to its result, seen by the driver."""
    worker: str | None = None
    """host:pid of the process that ran it."""
    skipped: bool = False
    """Already written by an earlier run (not run again)."""

    @property
    def overhead_s(self) -> float | None:
        """Driver-seen seconds less the seconds inside the worker: scheduling, start-up, argument and result
        transfer."""
        return None if self.task_s is None or self.seen_s is None else max(0.0, self.seen_s - self.task_s)

    def record(self) -> dict[str, Any]:
        return {
            "unit": self.unit.name,
            "ok": self.error is None,
            "skipped": self.skipped,
            "task_s": self.task_s,
            "seen_s": self.seen_s,
            "overhead_s": self.overhead_s,
            "worker": self.worker,
            **({"error": self.error} if self.error else {}),
        }


def ray_available() -> bool:
    """Whether Ray can be imported (``pip install "codgs-warp[ray]"``)."""
    return importlib.util.find_spec("ray") is not None


# ---------------------------------------------------------------------------------------------------- unit functions
def _zoo_unit(
    *, scene: str, preset: str, device, quick: bool, decode, encoder, seed=None, share=None
) -> dict[str, Any]:
    return scene_job(scene, (preset,), device, quick, decode, False, encoder, seed=seed)


def _zoo_dataset_unit(*, scene: str, device, quick: bool, encoder, seed=None, share=None) -> dict[str, Any]:
    e = zoo_scene(scene)
    frames = e.quick_frames if quick else e.frames
    seed = e.seed if seed is None else int(seed)
    path = synthetic_dataset(e.synth, frames=frames, gop=e.gop, seed=seed, device=device, progress=False, **encoder)
    return {"dataset": path}


def _bench_baselines(*, share=None, **kw) -> dict[str, Any]:
    return bench_baselines_unit(**kw)


def _bench_row(*, share, **kw) -> dict[str, Any]:
    return bench_config_unit(share=share, **kw)


def _capture(*, share=None, **kw) -> dict[str, Any]:
    return run_capture(**kw)


UNIT_FUNCTIONS: dict[str, Callable[..., Any]] = {
    "zoo": _zoo_unit,
    "zoo-dataset": _zoo_dataset_unit,
    "bench-baselines": _bench_baselines,
    "bench-row": _bench_row,
    "capture": _capture,
}
"""The functions units run, by :attr:`Unit.kind`."""


def execute(kind: str, name: str, kwargs: dict[str, Any], share=None) -> dict[str, Any]:
    """Run one unit where it was sent: ``{"result", "task_s", "worker"}`` (the task function of both the pool and
    Ray)."""
    folder = os.environ.get(PID_FOLDER_ENV)
    if folder:
        with open(os.path.join(folder, unit_file_name(name) + ".pid"), "w") as f:
            f.write(str(os.getpid()))
    t0 = time.perf_counter()
    result = UNIT_FUNCTIONS[kind](share=share, **kwargs)
    return {"result": result, "task_s": time.perf_counter() - t0, "worker": worker_label()}


def worker_label() -> str:
    """Which worker ran a unit, as results record it: ``local:PID``, or ``ray:NODE:PID`` with the first 8 hex digits
    of the Ray node's id inside a Ray worker. Results name no host: they are committed and shared."""
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        return f"ray:{ray.get_runtime_context().get_node_id()[:8]}:{os.getpid()}"
    return f"local:{os.getpid()}"


def unit_file_name(name: str) -> str:
    """``name`` with every character but letters, digits and ``-_.`` replaced by ``_`` (a file or folder name)."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


# ---------------------------------------------------------------------------------------------------- backends
class _Inline:
    """Units one after the other in this process."""

    slots = 1
    label = "local"

    def __init__(self):
        self.done: list = []

    def submit(self, unit: Unit, share):
        try:
            self.done.append((unit.name, execute(unit.kind, unit.name, unit.kwargs, share), None))
        except Exception as e:  # noqa: BLE001 - a failed unit is reported, the others run
            self.done.append((unit.name, None, _error_text(e)))
        return unit.name

    def wait(self, handles):
        out, self.done = self.done, []
        return out

    def put(self, value):
        return value

    def close(self):
        pass


class _Pool:
    """Units on ``jobs`` spawned processes (concurrent.futures); a process that dies fails the units then in flight,
    and a fresh pool runs the rest."""

    label = "local"

    def __init__(self, jobs: int):
        self.slots = jobs
        self.pool = self._new()
        self.futures: dict = {}

    def _new(self):
        return ProcessPoolExecutor(max_workers=self.slots, mp_context=multiprocessing.get_context("spawn"))

    def submit(self, unit: Unit, share):
        fut = self.pool.submit(execute, unit.kind, unit.name, unit.kwargs, share)
        self.futures[fut] = unit.name
        return fut

    def wait(self, handles):
        finished, _ = wait_futures(list(self.futures), return_when=FIRST_COMPLETED)
        out, broken = [], False
        for fut in finished:
            name = self.futures.pop(fut)
            try:
                out.append((name, fut.result(), None))
            except BrokenProcessPool as e:
                broken = True
                out.append((name, None, f"worker process lost ({e})"))
            except Exception as e:  # noqa: BLE001
                out.append((name, None, _error_text(e)))
        if broken:
            for fut, name in list(self.futures.items()):
                out.append((name, None, "worker process lost (the pool broke while it ran)"))
                self.futures.pop(fut)
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.pool = self._new()
        return out

    def put(self, value):
        return value

    def close(self):
        self.pool.shutdown(wait=True, cancel_futures=True)


class _Ray:
    """Units as Ray tasks: ``address`` "" starts a local Ray with ``jobs`` CPUs (default all), else joins that
    cluster. One CPU per task on the CPU device, one GPU (and a CPU) per task on CUDA; no retries."""

    label = "ray"

    def __init__(self, address: str, *, jobs: int | None, gpu: bool):
        try:
            import ray  # optional dependency (the ``ray`` extra); the one import of Ray, kept as self.ray
        except ImportError:
            raise RuntimeError(
                f'--ray: Ray is not installed; pip install "codgs-warp[ray]" ({RAY_PIN}), or run with --jobs N on '
                "this machine's processes"
            ) from None
        self.ray = ray
        self.started = not ray.is_initialized()
        if self.started:
            opts: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
            if address:
                ray.init(address=address, **opts)
            else:
                # "local": a Ray of its own, never one that `ray start` left running on this host
                ray.init(address="local", num_cpus=jobs or os.cpu_count(), num_gpus=None if gpu else 0, **opts)
        res = ray.cluster_resources()
        if gpu and res.get("GPU", 0) < 1:
            self.close()
            raise RuntimeError(
                f"--ray: the Ray cluster {address or '(local)'} has no GPU for --device cuda; start its nodes on hosts "
                "with CUDA cards (ray start ... --num-gpus N), or run on the CPU device"
            )
        self.slots = max(1, int(res.get("GPU" if gpu else "CPU", 1)))
        self.resources = {"num_cpus": 1, "num_gpus": 1 if gpu else 0}
        self.remote = ray.remote(execute)
        self.refs: dict = {}

    def submit(self, unit: Unit, share):
        ref = self.remote.options(name=unit.name, max_retries=0, **self.resources).remote(
            unit.kind, unit.name, unit.kwargs, share
        )
        self.refs[ref] = unit.name
        return ref

    def wait(self, handles):
        ready, _ = self.ray.wait(list(self.refs), num_returns=1)
        out = []
        for ref in ready:
            name = self.refs.pop(ref)
            try:
                out.append((name, self.ray.get(ref), None))
            except Exception as e:  # noqa: BLE001 - a task error or a lost worker: reported, the others run
                out.append((name, None, _error_text(getattr(e, "cause", None) or e)))
        return out

    def put(self, value):
        return self.ray.put(value)

    def close(self):
        if self.started:
            self.ray.shutdown()


def _error_text(e: BaseException) -> str:
    text = str(e).strip()
    lines = [ln for ln in text.splitlines() if ln.strip()]
    # Ray's errors start with a banner line; keep the first line that says what happened
    first = next((ln.strip() for ln in lines if not ln.startswith(("ray::", "\x1b"))), lines[0] if lines else "")
    return f"{type(e).__name__}: {first}" if first else type(e).__name__


# ---------------------------------------------------------------------------------------------------- the scheduler
def run_units(
    units: Sequence[Unit],
    *,
    ray: str | None = None,
    jobs: int | None = None,
    gpu: bool = False,
    done: dict[str, Outcome] | None = None,
    on_done: Callable[[Outcome, int, int], None] | None = None,
    info: dict[str, Any] | None = None,
) -> dict[str, Outcome]:
    """Run ``units``; returns {unit name: :class:`Outcome`}, in the order of ``units``.

    Args:
        ray: None: the local pool (``jobs`` processes; 1: this process); "": a local Ray (``jobs`` CPUs, default all);
            "HOST:PORT": the Ray cluster there.
        jobs: slots of the local pool or the local Ray (None: 1 for the pool, every CPU for Ray).
        gpu: one GPU per Ray task (``--device cuda``) instead of one CPU.
        done: outcomes of units already written (skipped, passed on to the result and to their dependants).
        on_done: called after every unit with (outcome, units finished, units in all).
        info: filled with the backend's ``backend`` ("local" | "ray"), ``workers`` (its slots) and ``start_s`` (the
            seconds it took to start or join: a local Ray's start-up, paid once per run).
    """
    names = [u.name for u in units]
    if len(set(names)) != len(names):
        raise ValueError("run_units: two units with one name")
    if jobs is not None and (isinstance(jobs, bool) or int(jobs) < 1):
        raise ValueError(f"jobs must be a positive integer, got {jobs!r}")
    outcomes: dict[str, Outcome] = dict(done or {})
    pending = [u for u in sorted(units, key=lambda u: -u.cost) if u.name not in outcomes]
    if pending:
        t0 = time.perf_counter()
        backend = _backend(ray, jobs, gpu, len(pending))
        if info is not None:
            info.update(backend=backend.label, workers=backend.slots, start_s=time.perf_counter() - t0)
        try:
            _Schedule(backend, outcomes, len(units), on_done).run(pending)
        finally:
            backend.close()
    return {n: outcomes[n] for n in names}


def _backend(ray: str | None, jobs: int | None, gpu: bool, n: int):
    if ray is not None:
        return _Ray(ray, jobs=jobs, gpu=gpu)
    if (jobs or 1) > 1:
        return _Pool(min(int(jobs), n))
    return _Inline()


class _Schedule:
    """At most one unit per slot of ``backend`` in flight; a unit starts once the unit it waits for has finished."""

    def __init__(self, backend, outcomes: dict[str, Outcome], total: int, on_done):
        self.backend, self.outcomes, self.total, self.on_done = backend, outcomes, total, on_done
        self.finished = len(outcomes)
        self.shares: dict[str, Any] = {}
        for name, o in outcomes.items():  # skipped units' shares, for their dependants
            self._share(name, o)

    def _share(self, name: str, o: Outcome) -> None:
        if o.error is None and isinstance(o.result, dict) and "share" in o.result and name not in self.shares:
            self.shares[name] = self.backend.put(o.result["share"])

    def finish(self, o: Outcome) -> None:
        self.outcomes[o.unit.name] = o
        self.finished += 1
        self._share(o.unit.name, o)
        if self.on_done is not None:
            self.on_done(o, self.finished, self.total)

    def run(self, pending: list[Unit]) -> None:
        flight: dict[str, tuple[Unit, float]] = {}
        while pending or flight:
            while pending and len(flight) < self.backend.slots:
                u = next((u for u in pending if u.after is None or u.after in self.outcomes), None)
                if u is None:
                    break
                pending.remove(u)
                dep = self.outcomes.get(u.after) if u.after else None
                if dep is not None and dep.error is not None and u.requires:
                    self.finish(Outcome(u, error=f"not run: {u.after} failed"))
                    continue
                flight[u.name] = (u, time.perf_counter())
                self.backend.submit(u, self.shares.get(u.after) if u.after else None)
            if not flight:  # what is left waits for units that are not in this run
                for u in pending:
                    self.finish(Outcome(u, error=f"not run: {u.after} is not among the units"))
                return
            for name, value, error in self.backend.wait(list(flight)):
                u, t0 = flight.pop(name)
                seen = time.perf_counter() - t0
                if error is not None:
                    self.finish(Outcome(u, error=error, seen_s=seen))
                else:
                    self.finish(
                        Outcome(u, value["result"], task_s=value["task_s"], seen_s=seen, worker=value["worker"])
                    )


def progress_printer(figures: Callable[[Any], str], stream=None) -> Callable[[Outcome, int, int], None]:
    """An ``on_done`` that prints one line per finished unit: its figures (``figures(result)``), its seconds and the
    worker, or its error."""

    def show(o: Outcome, k: int, n: int) -> None:
        out = stream or sys.stderr
        if o.error is not None:
            out.write(f"[{k}/{n}] {o.unit.name}: FAILED {o.error}\n")
        else:
            where = f" on {o.worker}" if o.worker else ""
            out.write(f"[{k}/{n}] {o.unit.name}: {figures(o.result)} ({o.task_s:.1f} s{where})\n")
        out.flush()

    return show


def say_skipped(done: dict[str, Outcome], commit: str | None) -> None:
    """One line on stderr naming the units an earlier run wrote (not run again)."""
    names = [n for n, o in done.items() if o.skipped]
    if names:
        sys.stderr.write(f"already written at commit {commit}, not run again: {', '.join(names)}\n")


def run_totals(
    outcomes: dict[str, Outcome], wall_s: float, backend: str, slots: int | None, start_s: float | None = None
) -> dict[str, Any]:
    """The run's totals: units done, skipped and failed, wall time and overhead per unit (median, max)."""
    ran = [o for o in outcomes.values() if not o.skipped]
    over = sorted(o.overhead_s for o in ran if o.overhead_s is not None)
    return {
        "backend": backend,
        "workers": slots,
        "units": len(outcomes),
        "done": sum(1 for o in ran if o.error is None),
        "skipped": sum(1 for o in outcomes.values() if o.skipped),
        "failed": sum(1 for o in ran if o.error is not None),
        "wall_s": wall_s,
        "start_s": start_s,
        "task_s": sum(o.task_s for o in ran if o.task_s is not None),
        "overhead_s_median": over[len(over) // 2] if over else None,
        "overhead_s_max": over[-1] if over else None,
    }


def totals_line(t: dict[str, Any]) -> str:
    """The last progress line: units done, skipped, failed; wall time; overhead per unit."""
    over = "" if t["overhead_s_median"] is None else f"; overhead per unit median {t['overhead_s_median']:.2f} s"
    if t["overhead_s_max"] is not None:
        over += f", max {t['overhead_s_max']:.2f} s"
    if t.get("start_s") is not None and t["backend"] == "ray":
        over += f"; Ray started (or joined) in {t['start_s']:.1f} s"
    return (
        f"{t['units']} units: {t['done']} done, {t['skipped']} skipped (already written), {t['failed']} failed; "
        f"{t['wall_s']:.0f} s wall on {t['workers']} {t['backend']} worker(s), {t['task_s']:.0f} s in the units{over}"
    )


def _missing(outcomes: dict[str, Outcome]) -> list[dict[str, Any]]:
    return [{"unit": n, "error": o.error} for n, o in outcomes.items() if o.error is not None]


def _commit(device) -> str | None:
    return run_info(device)["commit"]


def _read_json(path: str, kind: str) -> dict[str, Any] | None:
    """The JSON an earlier run wrote at ``path`` (None when there is none); ValueError naming the file when it is not
    JSON or not a ``kind`` result."""
    if not path or not os.path.exists(path):
        return None
    try:
        with open(path, encoding="utf-8") as f:
            old = json.load(f)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: cannot read the earlier run's JSON to resume it ({e}); move it away") from None
    if (
        not isinstance(old, dict)
        or (kind == "zoo" and old.get("kind") != "zoo")
        or (kind == "bench" and "rows" not in old)
    ):
        raise ValueError(f"{path}: not a {kind} JSON; give another --json or move the file away")
    return old


def _same_settings(path: str, old: dict[str, Any], new: dict[str, Any], keys: Sequence[str]) -> None:
    diff = [f"{k} {old.get(k)!r} there, {new.get(k)!r} now" for k in keys if old.get(k) != new.get(k)]
    if diff:
        raise ValueError(
            f"{path}: written by a run with other settings ({'; '.join(diff)}); its units cannot be reused: give "
            "another --json or move the file away"
        )


# ---------------------------------------------------------------------------------------------------- the zoo
def zoo_units(
    scenes=None,
    *,
    presets: Sequence[str] = ("medium",),
    device="cpu",
    quick: bool = False,
    threads: int | None = None,
    decode_backend: str = "thread",
    crf: float | None = None,
    seeds=None,
) -> list[Unit]:
    """One unit per zoo scene x seed x preset (and, with several presets, one per scene and seed that generates its
    dataset first). ``scenes``, ``seeds``: as :func:`codgs_warp.zoo.run_zoo`'s; a unit's name carries its seed where
    it is not the scene's own (``dome8 #1 x medium``)."""
    work = zoo_jobs(scenes, seeds)
    encoder = _zoo_encoder(presets, crf)
    decode = {"threads": threads, "decode_backend": decode_backend}
    units = []
    for e, seed in work:
        tag = e.name if seed == e.seed else f"{e.name} #{seed}"
        after = None
        if len(presets) > 1:  # the scene's units would all generate its dataset at once
            after = f"{tag} dataset"
            units.append(
                Unit(
                    after,
                    "zoo-dataset",
                    {"scene": e.name, "device": device, "quick": quick, "encoder": encoder, "seed": seed},
                    cost=1e12,
                )
            )
        for p in presets:
            units.append(
                Unit(
                    f"{tag} x {p}",
                    "zoo",
                    {
                        "scene": e.name,
                        "preset": p,
                        "device": device,
                        "quick": quick,
                        "decode": decode,
                        "encoder": encoder,
                        "seed": seed,
                    },
                    key=(e.name, seed, p),
                    after=after,
                    cost=scene_cost(e, quick),
                )
            )
    return units


def _zoo_encoder(presets: Sequence[str], crf) -> dict[str, Any]:
    """The writer's x264 options of ``crf``; ValueError for an unknown preset or a CRF outside 0..51."""
    for p in presets:
        try:
            UpdateConfig.from_spec(p)
        except ValueError as e:
            raise ValueError(f"zoo: {e}") from None
    if crf is not None and not 0 <= float(crf) <= 51:
        raise ValueError(f"zoo: crf must be within 0..51 (x264), got {crf!r}")
    return {} if crf is None else {"crf": float(crf)}


def _zoo_figures(sc: dict[str, Any]) -> str:
    if "dataset" in sc:
        return "dataset ready"
    r = next((r for r in sc["rows"] if r["group"] == "preset"), None)
    z = (r or {}).get("zoo", {})

    def f(v):
        return "-" if v is None or not math.isfinite(v) else f"{v:+.2f}"

    last, mean, flow = (f(z.get(k)) for k in ("delta_psnr_last", "delta_psnr", "codec_minus_flow_last"))
    return f"dPSNR last {last} dB, mean {mean}, codec-flow {flow}"


def _merge_scene(parts: dict[str, dict[str, Any]], presets: Sequence[str]) -> dict[str, Any]:
    """One scene's entry of the zoo JSON from the entries of its units ({preset: entry}), as run_zoo writes it with
    all the presets in one job: the baselines' rows once, flow+photo from the first preset with the refinement, then
    every preset's row."""
    first = next(parts[p] for p in presets if p in parts)
    sc = dict(first)
    rows = [r for r in first["rows"] if r["group"] == "baseline" and r["method"] != "flow+photo"]
    photo = next((p for p in presets if UpdateConfig.from_spec(p).photo.iterations > 0), None)
    fp = None
    if photo is not None and photo in parts:
        fp = next((r for r in parts[photo]["rows"] if r["method"] == "flow+photo"), None)
        if fp is not None:
            rows.append(fp)
    for p in presets:
        if p in parts:
            rows += [
                dict(r, zoo=dict(r["zoo"])) for r in parts[p]["rows"] if r["group"] == "preset" and r["label"] == p
            ]
    for r in rows:  # the presets against flow+photo (null without it), as run_zoo computes them
        if r["method"] != "codec":
            continue
        z, fz = r["zoo"], (fp or {}).get("zoo", {})
        for key, src in (("codec_minus_flow_photo_last", "delta_psnr_last"), ("codec_minus_flow_photo", "delta_psnr")):
            z[key] = None if fp is None or z.get(src) is None or fz.get(src) is None else z[src] - fz[src]
    sc["rows"] = rows
    uniq = {id(v): v for v in parts.values()}.values()
    sc["wall_s"] = sum(v.get("wall_s") or 0.0 for v in uniq)
    sc["warnings"] = sorted({w for v in uniq for w in v.get("warnings", [])})
    return sc


def gather_zoo(
    header: dict[str, Any], units: Sequence[Unit], outcomes: dict[str, Outcome], old: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The zoo JSON (:func:`codgs_warp.zoo.run_zoo`'s form) from the units' outcomes; units skipped take their rows
    from ``old`` (the earlier run's JSON); ``missing`` lists the units without a result and their errors."""
    presets = header["presets"]
    old_scenes = {(sc["scene"], sc.get("seed", 0)): sc for sc in (old or {}).get("scenes", [])}
    scenes = []
    for job in dict.fromkeys((u.kwargs["scene"], u.kwargs["seed"]) for u in units if u.kind == "zoo"):
        parts = {}
        for u in units:
            if u.kind != "zoo" or (u.kwargs["scene"], u.kwargs["seed"]) != job:
                continue
            o = outcomes.get(u.name)
            if o is not None and o.error is None:
                parts[u.kwargs["preset"]] = old_scenes[job] if o.skipped else o.result
        if parts:
            scenes.append(_merge_scene(parts, presets))
    out = dict(header)
    out["scenes"] = scenes
    if (old or {}).get("configs"):  # the configurations of the rows taken from the earlier run (zoo_compact)
        out["configs"] = dict(old["configs"])
    photo = any(UpdateConfig.from_spec(p).photo.iterations > 0 for p in presets)
    out["summary"] = zoo_summary(scenes, list(presets) + ["flow"] + (["flow+photo"] if photo else []))
    ref = header.get("reference")
    out["zoo_rule"] = {p: zoo_rule(scenes, p, ref) for p in presets if p != ref} if ref else {}
    out["missing"] = _missing(outcomes)
    out["pending"] = [u.name for u in units if u.name not in outcomes]
    out["complete"] = all(u.name in outcomes and outcomes[u.name].error is None for u in units)
    out["units"] = [o.record() for o in outcomes.values()]
    return out


def _zoo_done(units: Sequence[Unit], old: dict[str, Any] | None, commit: str | None) -> dict[str, Outcome]:
    """Outcomes of the units an earlier run (``old``) wrote at this commit: (scene, preset) rows present."""
    if not old or commit is None or old.get("commit") != commit:
        return {}
    have = {
        (sc["scene"], sc.get("seed", 0), r["label"])
        for sc in old.get("scenes", [])
        for r in sc["rows"]
        if r["group"] == "preset"
    }
    missing = {m["unit"] for m in old.get("missing", [])}
    done = {}
    for u in units:
        if u.kind == "zoo" and u.key in have and u.name not in missing:
            done[u.name] = Outcome(u, result=None, skipped=True)
    for u in units:  # a dataset unit is done when all its scene's units are
        if u.kind == "zoo-dataset" and all(v.name in done for v in units if v.after == u.name):
            done[u.name] = Outcome(u, result={"dataset": None}, skipped=True)
    return done


def run_zoo_units(
    scenes=None,
    *,
    presets: Sequence[str] = ("medium",),
    device="cpu",
    quick: bool = False,
    threads: int | None = None,
    decode_backend: str = "thread",
    crf: float | None = None,
    ray: str | None = None,
    jobs: int | None = None,
    json_path: str | None = None,
    on_update: Callable[[dict[str, Any]], None] | None = None,
    progress: bool = True,
    seeds=None,
    reference: str | None = None,
) -> dict[str, Any]:
    """The zoo as units (:func:`zoo_units`) through :func:`run_units`: the JSON of :func:`codgs_warp.zoo.run_zoo` with
    ``missing``, ``units`` (each one's seconds, overhead and worker) and ``run`` (:func:`run_totals`). With
    ``json_path`` an earlier run's JSON there is resumed: the units it wrote at this commit are not run again
    (ValueError naming the file when it holds a run with other settings). ``on_update`` gets the JSON after every
    unit (to write it as it grows)."""
    units = zoo_units(
        scenes,
        presets=presets,
        device=device,
        quick=quick,
        threads=threads,
        decode_backend=decode_backend,
        crf=crf,
        seeds=seeds,
    )
    header = _zoo_run_header(units, presets, device, quick, threads, decode_backend, jobs, crf, reference)
    old = _read_json(json_path, "zoo")
    if old is not None:
        _same_settings(json_path, old, header, ("quick", "device", "crf"))
    done = _zoo_done(units, old, header["commit"])
    show = progress_printer(_zoo_figures) if progress else None
    if progress:
        say_skipped(done, header["commit"])
    t0 = time.perf_counter()
    state: dict[str, Outcome] = dict(done)

    def on_done(o: Outcome, k: int, n: int) -> None:
        state[o.unit.name] = o
        if show:
            show(o, k, n)
        if on_update is not None:
            on_update(gather_zoo(header, units, state, old))

    info: dict[str, Any] = {"backend": "ray" if ray is not None else "local", "workers": None}
    outcomes = run_units(units, ray=ray, jobs=jobs, gpu=_gpu(device), done=done, on_done=on_done, info=info)
    header["jobs"] = info["workers"]
    out = gather_zoo(header, units, outcomes, old)
    out["run"] = run_totals(outcomes, time.perf_counter() - t0, info["backend"], info["workers"], info.get("start_s"))
    out["wall_s"] = out["run"]["wall_s"]
    if progress:
        sys.stderr.write(totals_line(out["run"]) + "\n")
    return out


def _zoo_run_header(units, presets, device, quick, threads, decode_backend, jobs, crf, reference) -> dict[str, Any]:
    """The zoo JSON before its scenes (:func:`codgs_warp.zoo.zoo_header`) with the seeds of ``units`` and the zoo
    rule's reference preset."""
    header = zoo_header(
        list(presets), device=device, quick=quick, threads=threads, decode_backend=decode_backend, jobs=jobs, crf=crf
    )
    header.update(seeds=sorted({u.kwargs["seed"] for u in units if u.kind == "zoo"}))
    header["reference"] = zoo_reference(presets, reference)
    return header


def _gpu(device) -> bool:
    return device is not None and str(device).startswith("cuda")


# ---------------------------------------------------------------------------------------------------- the sweep
def sweep_units(
    scene: str,
    *,
    presets: Sequence[str] = (),
    sweep=True,
    device=None,
    frames: int = 16,
    threads: int | None = None,
    decode_backend: str = "thread",
    flow: bool = True,
) -> list[Unit]:
    """The bench of one scene as units: the baselines' run, then one unit per preset, swept knob and encoder variant
    (:func:`codgs_warp.benchmark.bench_plan`), each waiting for the baselines' series."""
    plan = bench_plan(presets, sweep)
    decode = {"threads": threads, "decode_backend": decode_backend}
    common = {"scene": scene, "device": device, "frames": frames, "decode": decode}
    base = f"{scene}: baselines"
    units = [Unit(base, "bench-baselines", {**common, "flow": flow}, key=(scene, "baselines"), cost=1e12)]
    for group, label, cfg, encoder in plan:
        kw = {**common, "group": group, "label": label, "config": cfg, "encoder": encoder}
        units.append(Unit(f"{scene}: {label}", "bench-row", kw, key=(scene, label), after=base, requires=True))
    return units


def _sweep_figures(res: dict[str, Any]) -> str:
    rows = res["bench"]["rows"] if "bench" in res else [res]

    def f(v, spec):
        return "-" if v is None or not math.isfinite(v) else format(v, spec)

    return "; ".join(
        f"{r['label']} PSNR {f(r.get('psnr'), '.2f')}, dPSNR {f(r.get('delta_psnr'), '+.2f')}, e2e "
        f"{f(r.get('end_to_end_ms'), '.1f')} ms"
        for r in rows
    )


def gather_sweep(
    units: Sequence[Unit], outcomes: dict[str, Outcome], old: dict[str, Any] | None = None
) -> dict[str, Any] | None:
    """The bench JSON of one scene (:func:`codgs_warp.benchmark.run_bench`'s form) from its units; None when the
    baselines have no result. ``baseline_series`` keeps the static and oracle series for a rerun."""
    base = outcomes[units[0].name]
    if base.error is not None:
        return None
    if base.skipped:
        out = {k: v for k, v in old.items() if k not in ("rows", "missing", "units", "run")}
        share = old["baseline_series"]
        rows = [r for r in old["rows"] if r["group"] == "baseline"]
    else:
        out, share = dict(base.result["bench"]), base.result["share"]
        rows = list(out["rows"])
    old_rows = {r["label"]: r for r in (old or {}).get("rows", [])}
    for u in units[1:]:
        o = outcomes.get(u.name)
        if o is not None and o.error is None:
            rows.append(old_rows[u.kwargs["label"]] if o.skipped else o.result)
    out["rows"] = rows
    out["baseline_series"] = share
    out["missing"] = _missing({u.name: outcomes[u.name] for u in units if u.name in outcomes})
    out["pending"] = [u.name for u in units if u.name not in outcomes]
    out["complete"] = all(u.name in outcomes and outcomes[u.name].error is None for u in units)
    out["units"] = [outcomes[u.name].record() for u in units if u.name in outcomes]
    return out


def _sweep_done(units: Sequence[Unit], old: dict[str, Any] | None, commit: str | None) -> dict[str, Outcome]:
    if not old or commit is None or old.get("commit") != commit or "baseline_series" not in old:
        return {}
    labels = {r["label"] for r in old["rows"]}
    missing = {m["unit"] for m in old.get("missing", [])}
    done = {units[0].name: Outcome(units[0], result={"share": old["baseline_series"]}, skipped=True)}
    for u in units[1:]:
        if u.kwargs["label"] in labels and u.name not in missing:
            done[u.name] = Outcome(u, result=None, skipped=True)
    return done


def run_sweep_units(
    scenes: Sequence[str],
    *,
    presets: Sequence[str] = (),
    sweep=True,
    device=None,
    frames: int = 16,
    threads: int | None = None,
    decode_backend: str = "thread",
    flow: bool = True,
    ray: str | None = None,
    jobs: int | None = None,
    json_paths: dict[str, str] | None = None,
    on_update: Callable[[str, dict[str, Any]], None] | None = None,
    progress: bool = True,
) -> tuple[dict[str, dict[str, Any] | None], dict[str, Any]]:
    """The bench of ``scenes`` (presets and ``sweep``) as units through :func:`run_units`, all scenes at once:
    ({scene: its JSON, or None when its baselines failed}, :func:`run_totals`). ``json_paths``: {scene: JSON} of
    earlier runs to resume (the rows written at this commit are not run again). ``on_update(scene, json)`` after
    every unit of that scene."""
    opts = {"presets": presets, "sweep": sweep, "device": device, "frames": frames, "flow": flow}
    per = {s: sweep_units(s, threads=threads, decode_backend=decode_backend, **opts) for s in scenes}
    commit = _commit(device)
    olds, done = {}, {}
    for s in scenes:
        path = (json_paths or {}).get(s)
        olds[s] = _read_json(path, "bench")
        if olds[s] is not None:
            _same_settings(path, olds[s], {"frames": frames}, ("frames",))
        done.update(_sweep_done(per[s], olds[s], commit))
    units = [u for s in scenes for u in per[s]]
    show = progress_printer(_sweep_figures) if progress else None
    if progress:
        say_skipped(done, commit)
    state: dict[str, Outcome] = dict(done)
    scene_of = {u.name: s for s in scenes for u in per[s]}

    def on_done(o: Outcome, k: int, n: int) -> None:
        state[o.unit.name] = o
        if show:
            show(o, k, n)
        s = scene_of[o.unit.name]
        if on_update is not None and per[s][0].name in state:
            partial = gather_sweep(per[s], state, olds[s])
            if partial is not None:
                on_update(s, partial)

    t0 = time.perf_counter()
    info: dict[str, Any] = {"backend": "ray" if ray is not None else "local", "workers": None}
    outcomes = run_units(units, ray=ray, jobs=jobs, gpu=_gpu(device), done=done, on_done=on_done, info=info)
    totals = run_totals(outcomes, time.perf_counter() - t0, info["backend"], info["workers"], info.get("start_s"))
    outs = {s: gather_sweep(per[s], outcomes, olds[s]) for s in scenes}
    for out in outs.values():
        if out is not None:
            out["run"] = totals
    if progress:
        sys.stderr.write(totals_line(totals) + "\n")
    return outs, totals


# ---------------------------------------------------------------------------------------------------- captures
def run_capture(
    *,
    path: str,
    preset: str,
    out: str,
    device=None,
    frames: int | None = None,
    baselines: Sequence[str] = ("static",),
    threads: int | None = None,
    decode_backend: str = "thread",
) -> dict[str, Any]:
    """Stream the capture at ``path`` with ``preset`` into the folder ``out``: ``metrics.json``, ``frames.csv`` and
    ``gop_psnr_ssim.png`` as ``codgs-warp run --no-video`` writes them (what was streamed is written even when the
    stream stops early). Returns the batch's summary row of the capture."""
    ds = open_dataset(path)
    has_gt = bool(getattr(ds, "has_ground_truth", False))
    base = [b for b in baselines if has_gt or not BASELINE_REGISTRY[b].needs_ground_truth]
    ctl = StreamController(
        ds,
        UpdateConfig.from_spec(preset),
        device=device,
        baselines=base,
        threads=threads,
        decode_backend=decode_backend,
    )
    total = ds.num_frames if frames is None else min(int(frames), ds.num_frames)
    complete = False
    try:
        ctl.run(total)
        complete = True
    finally:
        if ctl.result is not None and ctl.result.frames:
            os.makedirs(out, exist_ok=True)
            metrics = ctl.result.to_dict()
            metrics["frames_requested"] = total
            metrics["frames_asked"] = frames
            metrics["complete"] = bool(complete and len(ctl.result.frames) == total)
            metrics["preset"] = preset
            metrics["capture"] = os.path.abspath(path)
            write_json(metrics, os.path.join(out, "metrics.json"))
            write_frames_csv(metrics, os.path.join(out, "frames.csv"))
            name = os.path.basename(os.path.normpath(path))
            save_figure(plot_gop(metrics, title=f"{name} — {preset}"), os.path.join(out, "gop_psnr_ssim.png"))
    if not ctl.result or not ctl.result.frames:
        raise ValueError(f"{path}: no frame could be streamed")
    return capture_row(metrics, out)


def capture_row(metrics: dict[str, Any], out: str) -> dict[str, Any]:
    """The batch's row of one capture's ``metrics.json``: the capture, preset, commit, frames and per method PSNR,
    ΔPSNR over static and ms per P-frame (means over the P-frames)."""
    methods = {}
    for m, d in metrics["methods"].items():
        s = d.get("summary", {})
        methods[m] = {
            "psnr_p": s.get("psnr_mean_p"),
            "ssim_p": s.get("ssim_mean_p"),
            "delta_psnr_p": s.get("delta_psnr_mean_gop_vs_static"),
            "end_to_end_ms": s.get("end_to_end_ms_mean_p"),
        }
    return {
        "capture": metrics.get("capture"),
        "preset": metrics.get("preset"),
        "commit": metrics.get("commit"),
        "out": out,
        "frames": metrics.get("frames"),
        "complete": metrics.get("complete"),
        "methods": methods,
    }


def capture_units(
    captures: Sequence[str],
    *,
    preset: str,
    out_root: str,
    device=None,
    frames: int | None = None,
    baselines: Sequence[str] = ("static",),
    threads: int | None = None,
    decode_backend: str = "thread",
) -> list[Unit]:
    """One unit per capture, each into ``<out_root>/<capture folder name>-<preset>`` (``-2``, ``-3`` ... where two
    captures share a name)."""
    units, seen = [], {}
    for path in captures:
        name = os.path.basename(os.path.normpath(path)) or "capture"
        seen[name] = seen.get(name, 0) + 1
        folder = f"{name}-{preset}" + ("" if seen[name] == 1 else f"-{seen[name]}")
        kw = {
            "path": os.path.abspath(path),
            "preset": preset,
            "out": os.path.abspath(os.path.join(out_root, unit_file_name(folder))),
            "device": device,
            "frames": frames,
            "baselines": tuple(baselines),
            "threads": threads,
            "decode_backend": decode_backend,
        }
        units.append(Unit(f"{folder}", "capture", kw, key=(os.path.abspath(path), preset)))
    return units


def _capture_done(units: Sequence[Unit], commit: str | None) -> dict[str, Outcome]:
    """Captures whose output folder holds a complete ``metrics.json`` of this preset, capture and commit."""
    done = {}
    for u in units:
        p = os.path.join(u.kwargs["out"], "metrics.json")
        if commit is None or not os.path.exists(p):
            continue
        try:
            with open(p, encoding="utf-8") as f:
                m = json.load(f)
        except (OSError, ValueError):
            continue  # unreadable: streamed again (and rewritten)
        if (
            m.get("complete")
            and m.get("commit") == commit
            and m.get("preset") == u.kwargs["preset"]
            and m.get("capture") == u.kwargs["path"]
            and m.get("frames_asked") == u.kwargs["frames"]
        ):
            done[u.name] = Outcome(u, result=capture_row(m, u.kwargs["out"]), skipped=True)
    return done


def _capture_figures(row: dict[str, Any]) -> str:
    c = row["methods"].get("codec", {})

    def f(v, spec):
        return "-" if v is None or not math.isfinite(v) else format(v, spec)

    return (
        f"{row['frames']} frames, PSNR P {f(c.get('psnr_p'), '.2f')}, dPSNR P {f(c.get('delta_psnr_p'), '+.2f')}, "
        f"e2e {f(c.get('end_to_end_ms'), '.1f')} ms -> {row['out']}"
    )


def run_batch(
    captures: Sequence[str],
    *,
    preset: str,
    out_root: str,
    device=None,
    frames: int | None = None,
    baselines: Sequence[str] = ("static",),
    threads: int | None = None,
    decode_backend: str = "thread",
    ray: str | None = None,
    jobs: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Stream every capture with ``preset``, each into its own folder under ``out_root`` (:func:`capture_units`),
    through :func:`run_units`; captures already streamed at this commit are skipped. Returns the batch JSON (also
    written to ``<out_root>/batch.json`` after every capture): ``rows``, ``missing``, ``units``, ``run``."""
    opts = {"device": device, "frames": frames, "baselines": baselines, "threads": threads}
    units = capture_units(captures, preset=preset, out_root=out_root, decode_backend=decode_backend, **opts)
    commit = _commit(device)
    done = _capture_done(units, commit)
    os.makedirs(out_root, exist_ok=True)
    path = os.path.join(out_root, "batch.json")
    show = progress_printer(_capture_figures) if progress else None
    if progress:
        say_skipped(done, commit)
    state: dict[str, Outcome] = dict(done)
    header = {"kind": "batch", "preset": preset, "commit": commit, "device": str(device) if device else None}

    def gather(outcomes: dict[str, Outcome]) -> dict[str, Any]:
        return _gather_batch(header, units, outcomes)

    def on_done(o: Outcome, k: int, n: int) -> None:
        state[o.unit.name] = o
        if show:
            show(o, k, n)
        write_json(gather(state), path)

    t0 = time.perf_counter()
    info: dict[str, Any] = {"backend": "ray" if ray is not None else "local", "workers": None}
    outcomes = run_units(units, ray=ray, jobs=jobs, gpu=_gpu(device), done=done, on_done=on_done, info=info)
    out = gather(outcomes)
    out["run"] = run_totals(outcomes, time.perf_counter() - t0, info["backend"], info["workers"], info.get("start_s"))
    out["json"] = path
    write_json(out, path)
    if progress:
        sys.stderr.write(totals_line(out["run"]) + "\n")
    return out


def _gather_batch(header: dict[str, Any], units: Sequence[Unit], outcomes: dict[str, Outcome]) -> dict[str, Any]:
    out = dict(header)
    out["rows"] = [outcomes[u.name].result for u in units if u.name in outcomes and outcomes[u.name].error is None]
    out["missing"] = _missing(outcomes)
    out["pending"] = [u.name for u in units if u.name not in outcomes]
    out["complete"] = len(out["rows"]) == len(units)
    out["units"] = [o.record() for o in outcomes.values()]
    return out


def format_batch_table(out: dict[str, Any]) -> str:
    """The batch's summary: one line per capture (codec's PSNR / ΔPSNR over static / ms per P-frame, frames, output
    folder), then the missing captures with their errors."""

    def f(v, spec):
        return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)

    head = ["capture", "preset", "frames", "PSNR P", "dPSNR P", "e2e ms", "output"]
    lines = []
    for r in out["rows"]:
        c = r["methods"].get("codec", {})
        lines.append(
            [
                os.path.basename(r["capture"] or ""),
                r["preset"],
                f(r["frames"], "d") + ("" if r["complete"] else " (stopped)"),
                f(c.get("psnr_p"), ".2f"),
                f(c.get("delta_psnr_p"), "+.2f"),
                f(c.get("end_to_end_ms"), ".1f"),
                r["out"],
            ]
        )
    widths = [max(len(h), *(len(ln[i]) for ln in lines)) if lines else len(h) for i, h in enumerate(head)]
    text = [
        "  ".join(c.ljust(w) if i in (0, 1, 6) else c.rjust(w) for i, (c, w) in enumerate(zip(ln, widths)))
        for ln in [head] + lines
    ]
    text += [f"missing: {m['unit']}: {m['error']}" for m in out["missing"]]
    return "\n".join(text)


# ---------------------------------------------------------------------------------------------------- comparing
def quality_rows(obj: Any) -> Any:
    """``obj`` (a JSON dict, a row, a list of them) without its times (:data:`TIMING_KEYS`): what is the same between
    two runs of the same units on the CPU device."""
    if isinstance(obj, dict):
        return {k: quality_rows(v) for k, v in obj.items() if k not in TIMING_KEYS}
    if isinstance(obj, list):
        return [quality_rows(v) for v in obj]
    return obj
