import json
import os
import shutil
import subprocess
import sys
from dataclasses import fields, replace

import pytest
import torch

import parallel
import train
from test_train import MICRO

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def micro_flags(cfg=MICRO) -> list:
    """The command line of a Config (the flags that differ from the defaults)."""
    return sum(([f"--{f.name.replace('_', '-')}", str(getattr(cfg, f.name))] for f in fields(train.Config)
                if f.name != "out" and getattr(cfg, f.name) != f.default), [])


def torchrun(*args, procs=2):
    """train.py under ``torchrun --standalone`` with ``procs`` CPU processes of one thread each."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={procs}",
                           "train.py", *args, "--device", "cpu"], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)


def rl_rows(run) -> list:
    rows = [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl"))]
    return [{k: v for k, v in r.items() if k not in ("stage", "rollout_s", "update_s")} for r in rows if r["stage"] == "rl"]


def test_a_world_of_one_needs_no_process_group():
    assert not torch.distributed.is_initialized()
    assert (parallel.rank(), parallel.world(), parallel.is_main()) == (0, 1, True)
    assert parallel.share(5) == range(5) and parallel.gather([1, 2]) == [1, 2]
    t = torch.arange(3.0)
    assert parallel.cat(t) is t and torch.equal(parallel.total(t), t)
    loss = lambda idx, g: 0.0  # noqa: E731
    assert parallel.data_parallel(torch.nn.Linear(1, 1), loss) is loss


@pytest.fixture(scope="module")
def one_process(tmp_path_factory):
    out = tmp_path_factory.mktemp("one")
    train.run(replace(MICRO, out=str(out), device="cpu"))
    return out


def test_two_processes_give_one_process_rl_to_float_tolerance(one_process, tmp_path):
    # The same SFT model and world model (the stages before RL), then RL on 2 processes.
    for f in ("demos.npz", "play.npz", "sft.pt", "world_model.pt", "stages.json"):
        shutil.copy2(one_process / f, tmp_path / f)
    res = torchrun(*micro_flags(), "--out", str(tmp_path), "--resume")
    assert res.returncode == 0, res.stderr[-3000:]
    one, two = rl_rows(one_process), rl_rows(tmp_path)
    assert len(one) == len(two) == MICRO.iterations
    for a, b in zip(one, two):
        assert a.keys() == b.keys()
        for k in a:
            assert b[k] == pytest.approx(a[k], rel=1e-4, abs=1e-6), (a["iteration"], k)
    pa = torch.load(one_process / "rl.pt")["state_dict"]
    pb = torch.load(tmp_path / "rl.pt")["state_dict"]
    moved = [k for k in pa if k.startswith("head.") and not torch.equal(pa[k], train.load_model(
        one_process / "sft.pt", train.WorldActionModel).state_dict()[k])]
    assert moved  # RL changed the action head, and both runs changed it alike
    assert all(torch.allclose(pa[k], pb[k], atol=1e-5) for k in pa)


def test_two_processes_write_the_files_of_one(one_process, tmp_path):
    res = torchrun(*micro_flags(), "--out", str(tmp_path))
    assert res.returncode == 0, res.stderr[-3000:]
    assert sorted(os.listdir(tmp_path)) == sorted(os.listdir(one_process))
    assert res.stdout.count("wall time") == 1  # rank 0 alone prints
    summary = json.load(open(tmp_path / "summary.json"))
    assert summary["eval"]["rl"]["episodes"] == MICRO.eval_episodes
    rows = [json.loads(line) for line in open(tmp_path / "metrics.jsonl")]
    assert [r["iteration"] for r in rows if r["stage"] == "rl"] == [1, 2]  # one writer: no row twice


def test_groups_that_do_not_split_evenly_are_a_flag_error(tmp_path):
    res = torchrun(*micro_flags(replace(MICRO, groups=3)), "--out", str(tmp_path / "run"))
    assert res.returncode != 0 and "--groups must be a multiple of the number of processes (2)" in res.stderr
    assert not (tmp_path / "run").exists()
