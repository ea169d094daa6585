"""Scale-out (issue: agent, item 7): rollouts in worker processes and on a local Ray cluster,
evaluation episodes as Ray tasks — each equal to the in-process run."""

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch

from bpp3d.agents.vec import BatchEnv, ProcessBatchEnv



def run_cli(*args):
    p = subprocess.run([sys.executable, "-m", "bpp3d.cli", *args], capture_output=True,
                       text=True, timeout=600)
    return p.returncode, p.stdout, p.stderr


def _cfg(**kw):
    from bpp3d.agents.actor_critic.train import TrainConfig

    base = dict(algo="a2c", lr=7e-4, steps=240, envs=4, eval_every=240, checkpoint_every=240,
                eval_episodes=2, channels=8, hidden=16, stability="centroid")
    return TrainConfig(**{**base, **kw})


def _weights(path):
    return torch.load(path / "checkpoint.pt", weights_only=True)["model"]


def test_process_batch_matches_in_process():
    a = BatchEnv(5, seed=3, bin_size=(10, 10, 10))
    b = BatchEnv(5, seed=3, bin_size=(10, 10, 10))
    rng = np.random.default_rng(0)
    with ProcessBatchEnv(b, 2) as pb:
        assert pb.sizes == [2, 3] or pb.sizes == [3, 2]
        for _ in range(40):
            _, _, mask = a.observations()
            assert all(np.array_equal(x, y) for x, y in zip(a.observations(), pb.observations()))
            acts = np.array([np.argwhere(m)[rng.integers(len(np.argwhere(m)))] for m in mask])
            ra, da = a.step(acts)
            rb, db = pb.step(acts)
            assert np.array_equal(ra, rb) and np.array_equal(da, db)
        (ua, ka), (ub, kb) = a.pop_episodes(), pb.pop_episodes()  # shard order, not env order
        assert sorted(zip(ua, ka)) == sorted(zip(ub, kb)) and len(ua) > 0
        local = pb.to_local()
    assert local.n == 5 and all(np.array_equal(x, y) for x, y in
                                zip(a.observations(), local.observations()))


def test_training_with_worker_processes_equals_in_process(tmp_path):
    from bpp3d.agents.actor_critic.train import train

    train(_cfg(), tmp_path / "inproc", log=lambda m: None)
    train(_cfg(rollout_workers=2), tmp_path / "procs", log=lambda m: None)
    a, b = _weights(tmp_path / "inproc"), _weights(tmp_path / "procs")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_bad_ray_address_is_one_line_error():
    code, out, err = run_cli("evaluate", "--policy", "dblf", "--episodes", "2",
                             "--ray", "127.0.0.1:1")
    assert code == 2 and "Ray" in err and "Traceback" not in err + out


# -- a local Ray cluster, loopback only, files in a temp folder --------------------------------
@pytest.fixture(scope="module")
def ray_cluster():
    # before Ray is imported: its constants decide whether 127.0.0.1 is swapped for the
    # machine's network address
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    pytest.importorskip("ray")
    ray_bin = Path(sys.executable).with_name("ray")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    tmp = tempfile.mkdtemp(prefix="bpr", dir="/tmp")  # short: Ray's socket paths are limited
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
    subprocess.run([str(ray_bin), "start", "--head", "--node-ip-address=127.0.0.1",
                    f"--port={port}", f"--temp-dir={tmp}", "--num-cpus=2",
                    "--include-dashboard=false", "--disable-usage-stats"],
                   env=env, check=True, capture_output=True, timeout=120)
    address = f"127.0.0.1:{port}"
    try:
        yield address
    finally:
        import ray

        if ray.is_initialized():
            ray.shutdown()
        subprocess.run([str(ray_bin), "stop", "--force"], env=env, capture_output=True,
                       timeout=120)
        shutil.rmtree(tmp, ignore_errors=True)


def test_ray_cluster_is_loopback_only(ray_cluster):
    from bpp3d.agents.vec import ray_init

    ray = ray_init(ray_cluster)
    nodes = ray.nodes()
    assert nodes and all(n["NodeManagerAddress"] == "127.0.0.1" for n in nodes)


def test_evaluate_on_ray_equals_serial(ray_cluster):
    from bpp3d.core import datasets
    from bpp3d.evaluate import evaluate

    ss = datasets.generate("rs", 6, 10, 5)
    a = evaluate("br", ss, rule="stacking_tree", ray_address=ray_cluster)["episodes"]
    b = evaluate("br", ss, rule="stacking_tree")["episodes"]
    assert [(r.utilization, r.items) for r in a] == [(r.utilization, r.items) for r in b]


def test_root_parallel_search_on_ray_equals_local_processes(ray_cluster):
    """--ray with --search-workers 2: the search workers are Ray actors, and every decision
    is the one the local worker processes make."""
    from bpp3d.core import datasets
    from bpp3d.evaluate import evaluate
    from bpp3d.search.parallel import close_pools

    ss = datasets.generate("rs", 2, 10, 7)
    spec = {"simulations": 24, "workers": 2, "batch": 4}
    try:
        a = evaluate("br", ss, rule="stacking_tree", lookahead=4, search=spec, record=True,
                     ray_address=ray_cluster)
        b = evaluate("br", ss, rule="stacking_tree", lookahead=4, search=spec, record=True)
    finally:
        close_pools()
    assert a["summary"]["search"]["ray"] is True and "ray" not in b["summary"]["search"]
    assert [r.placements for r in a["episodes"]] == [r.placements for r in b["episodes"]]
    assert a["summary"]["simulations_median"] == b["summary"]["simulations_median"] > 0


def test_cli_evaluate_on_ray(ray_cluster, tmp_path):
    code, out, err = run_cli("evaluate", "--policy", "dblf", "--episodes", "4", "--ray",
                             ray_cluster, "--json", str(tmp_path / "e.json"))
    assert code == 0, err
    ser = tmp_path / "s.json"
    assert run_cli("evaluate", "--policy", "dblf", "--episodes", "4", "--json", str(ser))[0] == 0
    a, b = json.loads((tmp_path / "e.json").read_text()), json.loads(ser.read_text())
    assert a["utilization_mean"] == b["utilization_mean"] and a["items_mean"] == b["items_mean"]


def test_training_on_ray_equals_in_process(ray_cluster, tmp_path):
    from bpp3d.agents.actor_critic.train import train

    train(_cfg(), tmp_path / "inproc", log=lambda m: None)
    r = train(_cfg(ray=ray_cluster, rollout_workers=2), tmp_path / "ray", log=lambda m: None)
    assert r["step"] == 240 and 0 < r["best_eval_utilization"] <= 1
    a, b = _weights(tmp_path / "inproc"), _weights(tmp_path / "ray")
    assert all(torch.equal(a[k], b[k]) for k in a)
