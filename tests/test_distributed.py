"""codgs_warp.distributed: units on a local pool and as Ray tasks on a two-worker cluster started by the test.

The cluster: ``ray start --head --block`` on 127.0.0.1 with one CPU and a second node (``ray start --address ...
--block``) with one CPU, both children of this test (their Popen); at the end both are sent SIGTERM (``--block``
stops its node's processes then) and killed after 30 s if still there. Without Ray installed these tests are
skipped; the pool's tests run anyway.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RAY = shutil.which("ray") or os.path.join(os.path.dirname(sys.executable), "ray")


def _ray_installed() -> bool:
    from codgs_warp.distributed import ray_available

    return ray_available() and os.path.exists(RAY)


needs_ray = pytest.mark.skipif(not _ray_installed(), reason='Ray is not installed (pip install "codgs-warp[ray]")')


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(port: int, timeout: float = 90.0) -> None:
    """Until the head's GCS accepts connections on 127.0.0.1:``port``."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise RuntimeError(f"the test cluster's head did not open port {port}")


def _wait_nodes(address: str, n: int, env: dict, timeout: float = 90.0) -> None:
    """Until ``n`` nodes are alive in the cluster at ``address`` (asked in a child process, so that this process
    keeps no Ray connection)."""
    code = (
        "import ray, sys; ray.init(address=sys.argv[1], log_to_driver=False, configure_logging=False); "
        "print(sum(1 for x in ray.nodes() if x['Alive'])); ray.shutdown()"
    )
    deadline = time.time() + timeout
    last = ""
    while time.time() < deadline:
        r = subprocess.run([sys.executable, "-c", code, address], capture_output=True, text=True, env=env, timeout=60)
        last = r.stdout.strip() + r.stderr[-500:]
        if r.returncode == 0 and r.stdout.strip().splitlines()[-1:] == [str(n)]:
            return
        time.sleep(1.0)
    raise RuntimeError(f"the test cluster did not come up with {n} nodes: {last}")


@pytest.fixture(scope="module")
def cluster(_user_cache):
    """A local Ray cluster of two one-CPU nodes on 127.0.0.1: (address, folder where units write their pid)."""
    if not _ray_installed():
        pytest.skip('Ray is not installed (pip install "codgs-warp[ray]")')
    temp = tempfile.mkdtemp(prefix="ray")
    pids = tempfile.mkdtemp(prefix="units")
    port = _free_port()
    address = f"127.0.0.1:{port}"
    env = dict(os.environ)
    env.update(
        PYTHONPATH=ROOT + os.pathsep + env.get("PYTHONPATH", ""),
        CODGS_WARP_CACHE=_user_cache,
        CODGS_WARP_UNIT_PIDS=pids,
        RAY_USAGE_STATS_ENABLED="0",
        MPLBACKEND="Agg",
    )
    common = ["--num-cpus", "1", "--num-gpus", "0", "--object-store-memory", str(200 << 20), "--block"]
    common += ["--disable-usage-stats"]
    head_cmd = [RAY, "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port), "--temp-dir", temp]
    procs = []
    log = open(os.path.join(pids, "cluster.log"), "w")
    try:
        procs.append(
            subprocess.Popen(
                head_cmd + ["--include-dashboard", "false"] + common, env=env, stdout=log, stderr=subprocess.STDOUT
            )
        )
        _wait_port(port)
        procs.append(
            subprocess.Popen(
                [RAY, "start", "--address", address, "--node-ip-address", "127.0.0.1"] + common,
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        )
        _wait_nodes(address, 2, env)
        yield address, pids
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)
        log.close()
        shutil.rmtree(temp, ignore_errors=True)
        shutil.rmtree(pids, ignore_errors=True)


def _kill_when_running(folder: str, unit: str, timeout: float = 300.0) -> threading.Thread:
    """A thread that waits for ``unit``'s pid file, lets it run a second, then kills its process (SIGKILL)."""
    from codgs_warp.distributed import unit_file_name

    path = os.path.join(folder, unit_file_name(unit) + ".pid")

    def kill():
        deadline = time.time() + timeout
        while time.time() < deadline and not os.path.exists(path):
            time.sleep(0.1)
        time.sleep(1.0)
        with open(path) as f:
            os.kill(int(f.read().strip()), signal.SIGKILL)

    t = threading.Thread(target=kill, daemon=True)
    t.start()
    return t


ZOO_ARGS = {"presets": ("light", "medium"), "quick": True, "device": "cpu", "progress": False}


@needs_ray
@pytest.mark.slow
def test_a_killed_worker_loses_its_unit_only_and_a_rerun_runs_just_that(cluster, tmp_path):
    """Two zoo units on the two-node cluster; the worker of one is killed mid-run: the run completes, that unit is
    reported missing with its error, the other's row is there; a rerun with the JSON runs the missing unit only."""
    from codgs_warp.distributed import run_zoo_units
    from codgs_warp.outputs import write_json

    address, pids = cluster
    path = str(tmp_path / "zoo.json")
    killer = _kill_when_running(pids, "tiny-300 x medium")
    out = run_zoo_units("tiny-300", ray=address, json_path=path, on_update=lambda d: write_json(d, path), **ZOO_ARGS)
    killer.join(timeout=5)
    assert [m["unit"] for m in out["missing"]] == ["tiny-300 x medium"], out["missing"]
    assert out["missing"][0]["error"], "the lost unit's error is reported"
    assert not out["complete"]
    (sc,) = out["scenes"]
    assert [r["label"] for r in sc["rows"] if r["group"] == "preset"] == ["light"]
    with open(path) as f:
        assert json.load(f)["missing"] == out["missing"]  # the written JSON says so too
    again = run_zoo_units("tiny-300", ray=address, json_path=path, **ZOO_ARGS)
    ran = [u["unit"] for u in again["units"] if not u["skipped"] and " x " in u["unit"]]
    assert ran == ["tiny-300 x medium"] and again["complete"] and not again["missing"]
    (sc2,) = again["scenes"]
    assert [r["label"] for r in sc2["rows"] if r["group"] == "preset"] == ["light", "medium"]
    assert again["run"]["workers"] == 2
    # the rows through Ray and through the local pool are the same bit for bit (times aside) on the CPU device
    from codgs_warp.distributed import quality_rows

    local = run_zoo_units("tiny-300", jobs=2, json_path=None, **ZOO_ARGS)
    assert local["run"]["backend"] == "local" and local["complete"]
    assert quality_rows(local["scenes"]) == quality_rows(again["scenes"])


@needs_ray
@pytest.mark.slow
def test_sweep_rows_through_ray_are_run_bench_rows(cluster, tmp_path):
    """bench --sweep KNOB --ray ADDRESS on the cluster: the baselines' unit, then the rows against its series; the
    same rows (times aside) as run_bench in this process."""
    from codgs_warp.benchmark import run_bench
    from codgs_warp.cli import main
    from codgs_warp.distributed import quality_rows

    address, _ = cluster
    path = str(tmp_path / "sweep.json")
    argv = ["bench", "--scene", "tiny", "--frames", "6", "--device", "cpu", "--presets", "none", "--no-flow"]
    assert main(argv + ["--sweep", "anchor", "--json", path, "--ray", address]) == 0
    with open(path) as f:
        d = json.load(f)
    assert d["complete"] and not d["missing"] and d["run"]["backend"] == "ray"
    ref = run_bench("tiny", presets=(), sweep=["anchor"], device="cpu", frames=6, flow=False, progress=False)
    assert [r["label"] for r in d["rows"]] == [r["label"] for r in ref["rows"]]
    assert quality_rows(d["rows"]) == quality_rows(ref["rows"])
    # a rerun with the same --json finds every row written at this commit and runs none
    assert main(argv + ["--sweep", "anchor", "--json", path, "--ray", address]) == 0
    with open(path) as f:
        again = json.load(f)
    assert all(u["skipped"] for u in again["units"]) and again["rows"] == d["rows"]


def test_a_bad_capture_is_reported_while_the_others_stream(tmp_path, capsys):
    """codgs-warp batch GOOD BAD: GOOD streams into its own folder, BAD is named with its error, the table and
    batch.json list both; exit 1; a rerun skips GOOD (already streamed at this commit)."""
    from codgs_warp.cli import main
    from codgs_warp.synth.cache import synthetic_dataset

    good = synthetic_dataset("tiny", frames=6, gop=None, seed=0, device="cpu", progress=False)
    bad = tmp_path / "bad-capture"
    bad.mkdir()
    (bad / "dataset.json").write_text("{ not json")
    out = tmp_path / "batch"
    argv = ["batch", good, str(bad), "--preset", "light", "--frames", "3", "--device", "cpu", "--out", str(out)]
    assert main(argv) == 1
    text = capsys.readouterr()
    with open(out / "batch.json") as f:
        d = json.load(f)
    assert [m["unit"] for m in d["missing"]] == ["bad-capture-light"] and d["missing"][0]["error"]
    assert len(d["rows"]) == 1 and d["rows"][0]["frames"] == 3
    name = os.path.basename(good)
    assert os.path.exists(out / f"{name}-light" / "metrics.json")
    assert os.path.exists(out / f"{name}-light" / "frames.csv")
    assert "missing: bad-capture-light" in text.out and f"{name}-light" in text.err
    assert main(argv) == 1
    with open(out / "batch.json") as f:
        d2 = json.load(f)
    assert [u["unit"] for u in d2["units"] if u["skipped"]] == [f"{name}-light"]
    assert d2["rows"] == d["rows"]


def test_a_json_of_other_settings_is_not_resumed(tmp_path):
    """A --json written with other settings (here not --quick) is refused with its path named, not overwritten."""
    from codgs_warp.distributed import run_zoo_units

    path = tmp_path / "zoo.json"
    path.write_text(json.dumps({"kind": "zoo", "quick": False, "device": "cpu", "crf": None, "scenes": []}))
    with pytest.raises(ValueError, match="zoo.json: written by a run with other settings"):
        run_zoo_units("tiny-300", quick=True, json_path=str(path), progress=False)
    assert json.loads(path.read_text())["quick"] is False
    with pytest.raises(ValueError, match="unknown scene"):
        run_zoo_units("nosuch", quick=True, progress=False)


def test_ray_missing_is_a_clear_error(monkeypatch):
    """Without Ray, --ray says how to install it (or to use --jobs)."""
    import builtins

    from codgs_warp.distributed import Unit, run_units

    real = builtins.__import__

    def no_ray(name, *a, **kw):
        if name == "ray":
            raise ImportError("no ray")
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(RuntimeError, match=r"codgs-warp\[ray\]"):
        run_units([Unit("u", "capture", {})], ray="")


def test_the_ray_flags_parse():
    """--ray alone: a local Ray (""); --ray ADDRESS: that cluster; absent: None (the local pool or run_zoo)."""
    from codgs_warp.cli import build_parser

    p = build_parser()
    assert p.parse_args(["bench", "--zoo"]).ray is None
    assert p.parse_args(["bench", "--zoo", "--ray"]).ray == ""
    assert p.parse_args(["bench", "--sweep", "anchor", "--ray", "10.0.0.1:6379"]).ray == "10.0.0.1:6379"
    a = p.parse_args(["batch", "a", "b", "--preset", "light", "--ray"])
    assert a.captures == ["a", "b"] and a.ray == "" and a.preset == "light"


def test_a_missing_capture_is_refused_before_anything_runs(tmp_path):
    from codgs_warp.cli import main

    out = tmp_path / "out"
    assert main(["batch", str(tmp_path / "nosuch"), "--out", str(out)]) == 2
    assert not out.exists()


def test_the_ray_extra_pins_the_release_the_runner_names():
    import tomllib

    from codgs_warp.distributed import RAY_PIN

    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        extras = tomllib.load(f)["project"]["optional-dependencies"]
    assert extras["ray"] == [RAY_PIN] and RAY_PIN in extras["test"]


@needs_ray
def test_cuda_units_on_a_ray_without_gpus_are_refused(cluster):
    """--device cuda asks one GPU per task: a cluster without any is refused at once rather than waiting forever."""
    from codgs_warp.distributed import Unit, run_units

    with pytest.raises(RuntimeError, match="has no GPU"):
        run_units([Unit("u", "capture", {})], ray=cluster[0], gpu=True)


def test_zoo_units_are_a_scene_a_seed_and_a_preset():
    # --seeds 0,1 with two presets: per scene and seed a dataset unit, then one unit per preset waiting for it, keyed
    # by (scene, seed, preset); a seed that is the scene's own keeps the plain name (reruns of seedless JSONs match)
    from codgs_warp.distributed import zoo_units
    from codgs_warp.zoo import ZOO

    own = ZOO["dome8"].seed
    other = own + 1
    units = zoo_units("dome8", presets=("medium", "light"), seeds=f"{own},{other}")
    zoo = [u for u in units if u.kind == "zoo"]
    assert [u.key for u in zoo] == [("dome8", s, p) for s in (own, other) for p in ("medium", "light")]
    assert [u.name for u in zoo] == [
        "dome8 x medium",
        "dome8 x light",
        f"dome8 #{other} x medium",
        f"dome8 #{other} x light",
    ]
    data = {u.name: u for u in units if u.kind == "zoo-dataset"}
    assert sorted(data) == sorted(["dome8 dataset", f"dome8 #{other} dataset"])
    assert all(data[u.after].kwargs["seed"] == u.kwargs["seed"] for u in zoo)
    assert [u.kind for u in zoo_units("dome8", presets=("medium",))] == ["zoo"]  # one preset: no dataset unit
    with pytest.raises(ValueError, match="unknown scene"):
        zoo_units("nosuch")


def test_a_local_unit_names_its_worker_by_process_id_only(monkeypatch):
    # results are committed and shared: a unit run outside Ray is labelled local:PID, with no host name in it
    from codgs_warp import distributed

    monkeypatch.setitem(distributed.UNIT_FUNCTIONS, "echo", lambda share=None, **kw: kw)
    out = distributed.execute("echo", "unit one", {"a": 1})
    assert out["result"] == {"a": 1} and out["task_s"] >= 0
    assert out["worker"] == f"local:{os.getpid()}"
    assert socket.gethostname() not in out["worker"]
