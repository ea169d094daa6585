"""CLI smoke tests: the commands run, bad input gives one line and exit code 2."""

import json
import os
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from bpp3d.cli import app
from bpp3d.core import datasets

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_generate_and_evaluate_roundtrip(tmp_path):
    f = tmp_path / "s.npz"
    r = run("generate", "--kind", "cut2", "--count", "20", "--resolution", "10", "--seed", "0",
            "-o", f)
    assert r.exit_code == 0, r.output
    assert len(datasets.load(f)) == 20
    js, pl = tmp_path / "r.json", tmp_path / "p.jsonl"
    r = run("evaluate", "--policy", "dblf", "--dataset", f, "--episodes", "5",
            "--json", js, "--save-placements", pl)
    assert r.exit_code == 0, r.output
    s = json.loads(js.read_text())
    for k in ("policy", "dataset", "resolution", "stability", "episodes", "utilization_mean",
              "utilization_std", "items_mean", "decision_ms_median", "decision_ms_p99"):
        assert k in s
    assert s["episodes"] == 5 and 0 < s["utilization_mean"] <= 1
    lines = [json.loads(x) for x in pl.read_text().splitlines()]
    assert len(lines) == 5 and lines[0]["bin"] == [10, 10, 10]
    p = lines[0]["placements"][0]
    assert set(p) == {"item", "size", "pos", "orientation"}
    assert lines[0]["utilization"] == pytest.approx(
        sum(a * b * c for a, b, c in (q["size"] for q in lines[0]["placements"])) / 1000)


def test_evaluate_named_dataset_workers(tmp_path):
    js = tmp_path / "r.json"
    r = run("evaluate", "--policy", "random", "--dataset", "rs", "--episodes", "6",
            "--workers", "2", "--stability", "heuristic", "--json", js)
    assert r.exit_code == 0, r.output
    assert json.loads(js.read_text())["stability"] == "heuristic"


@pytest.mark.parametrize("args, msg", [
    (["evaluate", "--policy", "genius"], "unknown policy"),
    (["evaluate", "--stability", "magic"], "unknown stability rule"),
    (["evaluate", "--dataset", "nope"], "unknown dataset"),
    (["generate", "--kind", "zz", "-o", "x.npz"], "unknown data kind"),
    (["generate", "--kind", "rs", "--resolution", "7", "-o", "x.npz"], "divisible by 10"),
])
def test_bad_names_exit_2(tmp_path, args, msg):
    os.chdir(tmp_path)
    r = run(*args)
    assert r.exit_code == 2
    assert msg in r.output
    assert "Traceback" not in r.output
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize("content, msg", [
    ("", "empty"),
    ("1,2,3\n4,-5,6\n", "size"),
    ("1,2,3\n11,2,2\n", "does not fit"),
    ("1,2\n", ""),
    ("a,b,c\nx,y,z\n", ""),
])
def test_bad_dataset_file_exit_2(tmp_path, content, msg):
    f = tmp_path / "bad.csv"
    f.write_text(content)
    out = tmp_path / "r.json"
    r = run("evaluate", "--dataset", f, "--json", out)
    assert r.exit_code == 2, r.output
    assert msg in r.output and "Traceback" not in r.output
    assert not out.exists()


def test_real_entry_point_one_line_error(tmp_path):
    f = tmp_path / "broken.npz"
    f.write_bytes(b"not a zip file")
    p = subprocess.run([sys.executable, "-m", "bpp3d.cli", "evaluate", "--dataset", str(f)],
                       capture_output=True, text=True)
    assert p.returncode == 2
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "Traceback" not in p.stderr


def test_bench_json(tmp_path):
    js = tmp_path / "b.json"
    r = run("bench", "--quick", "--json", js)
    assert r.exit_code == 0, r.output
    b = json.loads(js.read_text())
    assert set(b["mask_ms"]) >= {"none", "heuristic", "centroid"}
    assert set(b["mask_ms"]["heuristic"]) == {"10", "100"}
    assert b["env_steps_per_s"]["10"] > 0
    assert set(b["bin_ops_us"]["10"]) == {"copy", "place_undo", "copy_with_tree",
                                         "place_undo_with_tree"}
    pm = b["policy_ms"]  # the model's pass, contiguous and channels-last, per batch size
    assert pm["policy"] == "pretrained:rs-10" and set(pm["nchw"]) == set(pm["nhwc"]) == \
        {"1", "16", "160"}
    assert all(v > 0 for f in ("nchw", "nhwc") for v in pm[f].values())
    assert "greedy pass" in r.output


def test_rule_lists_keep_options_with_their_rule():
    from bpp3d.cli import _rule_list

    assert _rule_list("stacking_tree:lp=2,mu=0.25,centroid, heuristic:r4=0.5") == \
        ["stacking_tree:lp=2,mu=0.25", "centroid", "heuristic:r4=0.5"]


def test_bench_bad_rules():
    r = run("bench", "--rules", "stacking_tree,gravity")
    assert r.exit_code == 2 and "unknown stability rule 'gravity'" in r.output
    r = run("bench", "--rules", ",")
    assert r.exit_code == 2 and "at least one rule" in r.output


def test_demo(tmp_path):
    r = run("demo", "--episodes", "3", "--out", tmp_path)
    assert r.exit_code == 0, r.output
    assert (tmp_path / "demo_bin.png").stat().st_size > 1000
    assert "dblf" in r.output
    assert "RS 100×100×100" in r.output and "pretrained:rs-100" in r.output


@pytest.mark.parametrize("args, msg", [
    (["evaluate", "--bogus"], "No such option"),
    (["generate", "--kind", "rs", "--count", "0", "-o", "x.npz"], "--count"),
    (["evaluate", "--save-placements", "/nonexistent/dir/p.jsonl"], "does not exist"),
])
def test_usage_errors_one_line(tmp_path, args, msg):
    p = subprocess.run([sys.executable, "-m", "bpp3d.cli", *args], capture_output=True,
                       text=True, cwd=tmp_path)
    assert p.returncode == 2
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and msg in err[0], p.stderr
    assert not list(tmp_path.iterdir())


def test_file_keeps_its_bin_size(tmp_path):
    f = tmp_path / "r20.json"
    datasets.save(datasets.generate("rs", 3, 20, 0), f)
    js = tmp_path / "r.json"
    assert run("evaluate", "--dataset", f, "--json", js).exit_code == 0
    assert json.loads(js.read_text())["bin"] == [20, 20, 20]
    r = run("evaluate", "--dataset", f, "--resolution", "10")
    assert r.exit_code == 2 and "differs" in r.output


def test_nonunit_set_on_a_grid_the_unit_set_does_not_divide(tmp_path):
    # non-unit sizes round up to any grid; the env must not check the bin against the
    # default (unit, 125-type) set, which needs sides divisible by 10
    f = tmp_path / "nu7.npz"
    datasets.save(datasets.generate("rs", 2, 7, 0, nonunit=True), f)
    js = tmp_path / "r.json"
    r = run("evaluate", "--policy", "br", "--dataset", f, "--json", js)
    assert r.exit_code == 0, r.output
    out = json.loads(js.read_text())
    assert out["bin"] == [7, 7, 7] and 0 < out["utilization_mean"] <= 1


def test_model_off_its_grid_is_one_line(tmp_path):
    f = tmp_path / "b12.json"
    f.write_text('{"bin": [12, 12, 12], "sequences": [[[2, 3, 4], [5, 5, 5]]]}')
    r = run("evaluate", "--dataset", f, "--policy", "pretrained:rs-10")
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert "'pretrained:rs-10' plays 10×10×10 bins or integer multiples" in r.output
    r = run("train", "--resolution", "10", "--bc", "pretrained:rs-100", "--out", tmp_path / "r")
    assert r.exit_code == 2 and "plays 100×100×100 bins" in r.output  # before anything runs
    assert not (tmp_path / "r").exists()


def test_train_smoke_and_resume(tmp_path):
    out = tmp_path / "run"
    args = ["train", "--algo", "a2c", "--steps", "800", "--envs", "4", "--eval-every", "400",
            "--no-cond", "--reward-beta", "0", "--out", out]
    r = run(*args)
    assert r.exit_code == 0, r.output
    assert (out / "checkpoint.pt").exists() and (out / "best.pt").exists()
    assert any((out / "tb").iterdir())  # TensorBoard events
    r = run(*args[:4], "1200", *args[5:], "--resume")
    assert r.exit_code == 0 and "1200 steps" in r.output
    import torch

    ck = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ck["config"]["conditional"] is False and ck["state"]["step"] == 1200


@pytest.mark.parametrize("args, msg", [
    (["train", "--dataset", "zz", "--out", "r"], "unknown dataset"),
    (["train", "--algo", "sgd", "--out", "r"], "unknown algorithm"),
    (["train", "--resolution", "7", "--out", "r"], "divisible by 10"),
    (["train", "--heads", "deep", "--out", "r"], "unknown heads"),
    (["train", "--bc", "oracle", "--out", "r"], "unknown policy"),
])
def test_train_bad_input(tmp_path, args, msg):
    os.chdir(tmp_path)
    r = run(*args)
    assert r.exit_code == 2 and msg in r.output


@pytest.mark.parametrize("args, msg", [
    (["--lookahead", "3", "--plans", "some"], "unknown --plans 'some'"),
    (["--lookahead", "3", "--node-sampling", "zipf"], "unknown node sampling"),
    (["--lookahead", "3", "--virtual-rule", "physics"], "unknown virtual rule 'physics'"),
])
def test_evaluate_bad_search_options(args, msg):
    r = run("evaluate", "--policy", "br", "--dataset", "rs", "--episodes", "1", *args)
    assert r.exit_code == 2 and msg in r.output and "Traceback" not in r.output


def test_evaluate_lookahead_batched_and_any_plans(tmp_path):
    out = tmp_path / "la.json"
    r = run("evaluate", "--policy", "br", "--dataset", "rs", "--episodes", "1", "--lookahead",
            "3", "--simulations", "8", "--search-batch", "4", "--plans", "any", "--json", str(out))
    assert r.exit_code == 0, r.output
    s = json.loads(out.read_text())
    assert s["search"]["batch"] == 4 and s["search"]["buildable"] is False
    assert s["search"]["virtual_rule"] == "same"
    assert 0 < s["simulations_median"] <= 8


def test_evaluate_time_budget(tmp_path):
    out = tmp_path / "la.json"
    r = run("evaluate", "--policy", "br", "--dataset", "rs", "--episodes", "1", "--lookahead",
            "3", "--simulations", "100000", "--time-budget", "1e-6", "--search-batch", "4",
            "--json", str(out))
    assert r.exit_code == 0, r.output
    s = json.loads(out.read_text())  # the budget, not the cap, stopped every search
    assert s["search"]["time_budget"] == pytest.approx(1e-9) and s["simulations_median"] == 4


# -- a missing optional dependency: one line naming the extra ---------------------------------
_NO_TORCH = ("import sys; sys.modules['torch'] = None\n"  # `import torch` now fails
             "from bpp3d.cli import main; sys.argv = ['bpp3d', *sys.argv[1:]]; main()\n")


@pytest.mark.parametrize("args, extra", [
    (["evaluate", "--policy", "pretrained:rs-10", "--episodes", "1"], "torch"),
    (["evaluate", "--policy", "pretrained:rs-10+critic", "--episodes", "1"], "torch"),
    (["train", "--steps", "1", "--out", "run"], "train"),
])
def test_missing_torch_is_one_line_naming_the_extra(tmp_path, args, extra):
    p = subprocess.run([sys.executable, "-c", _NO_TORCH, *args], capture_output=True,
                       text=True, cwd=tmp_path, timeout=120)
    assert p.returncode == 2, p.stderr
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in p.stderr, p.stderr
    assert err[0].startswith("error:") and "needs torch" in err[0]
    assert f"pip install 'bpp3d[{extra}]'" in err[0]
    if args[0] == "evaluate":
        assert args[2] in err[0]  # names the policy
    assert not list(tmp_path.iterdir())


def test_missing_extra_only_for_optional_modules():
    from bpp3d.extras import MissingExtra, missing_extra, requires

    m = missing_extra(ModuleNotFoundError("no", name="pybullet"), "physics-check")
    assert isinstance(m, MissingExtra) and "pip install 'bpp3d[physics]'" in str(m)
    assert missing_extra(ModuleNotFoundError("no", name="torchvision_x"), "x") is None
    with pytest.raises(ModuleNotFoundError) as e:  # a bug, not a missing extra: unchanged
        with requires("x"):
            raise ModuleNotFoundError("No module named 'bpp3d.nope'", name="bpp3d.nope")
    assert not isinstance(e.value, MissingExtra)


def test_evaluate_threads_are_recorded_and_change_no_result(tmp_path):
    """``--threads`` sets torch's intra-op threads in each process: a speed knob only."""
    outs = []
    for t in ("1", "2"):
        out = tmp_path / f"t{t}.json"
        r = run("evaluate", "--policy", "pretrained:rs-10", "--dataset", "rs", "--episodes", "3",
                "--threads", t, "--json", str(out))
        assert r.exit_code == 0, r.output
        outs.append(json.loads(out.read_text()))
    assert [o["threads"] for o in outs] == [1, 2]
    assert outs[0]["utilization_per_episode"] == outs[1]["utilization_per_episode"]
    r = run("evaluate", "--policy", "br", "--dataset", "rs", "--episodes", "1", "--threads", "0")
    assert r.exit_code == 2 and "Traceback" not in r.output
