"""Several machines with PyTorch's own launcher: torchrun's c10d rendezvous across two "nodes" (here two torchrun
processes on one machine) and SLURM's srun environment give the same training as one node with two processes."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from nsmae.errors import ConfigError
from nsmae.runner.dist import first_host, slurm_env

REPO = Path(__file__).resolve().parents[2]
TRAIN = REPO / "train.py"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "RANK", "LOCAL_RANK", "WORLD_SIZE",
                                                                    "MASTER_"))}
    env["PYTHONPATH"] = str(REPO / "examples" / "toy_regression") + os.pathsep + env.get("PYTHONPATH", "")
    env["OMP_NUM_THREADS"] = "1"
    env.update({k: str(v) for k, v in extra.items()})
    return env


def _weights(work: Path) -> dict:
    return torch.load(work / "latest.pth", weights_only=True)["state_dict"]


def _run_all(cmds: list[list], envs: list[dict], cwd: Path) -> None:
    procs = [subprocess.Popen([str(c) for c in cmd], env=env, cwd=cwd, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for cmd, env in zip(cmds, envs)]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    for p, out in zip(procs, outs):
        assert p.returncode == 0, out[-3000:]


@pytest.fixture
def ddp_cfg(write_toy_config):
    # 2 ranks x batch 4; the toy trains in seconds.
    return write_toy_config("ddp.py", train_cfg=dict(by_epoch=True, max_epochs=2),
                            train_dataloader=dict(batch_size=4, num_workers=0,
                                                  dataset=dict(type="ToyRegressionDataset", num_samples=64, seed=0)))


def _one_node(ddp_cfg, tmp_path) -> dict:
    work = tmp_path / "one_node"
    _run_all([[sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", TRAIN,
               ddp_cfg, "--work-dir", work, "--launcher", "pytorch"]], [_env()], tmp_path)
    return _weights(work)


def test_two_nodes_by_c10d_rendezvous_train_as_one_node_with_two_processes(tmp_path, ddp_cfg):
    ref = _one_node(ddp_cfg, tmp_path)
    work = tmp_path / "two_nodes"
    port = _free_port()
    node = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "2", "--nproc-per-node", "1",
            "--rdzv-backend", "c10d", "--rdzv-endpoint", f"127.0.0.1:{port}", "--rdzv-id", "nsmae-test",
            TRAIN, ddp_cfg, "--work-dir", work, "--launcher", "pytorch"]
    _run_all([node, node], [_env(), _env()], tmp_path)
    got = _weights(work)
    assert torch.load(work / "latest.pth", weights_only=True)["meta"]["world_size"] == 2
    for k, v in ref.items():
        torch.testing.assert_close(got[k], v, rtol=0, atol=0, msg=k)


def test_srun_tasks_train_as_torchrun_does(tmp_path, ddp_cfg):
    ref = _one_node(ddp_cfg, tmp_path)
    work = tmp_path / "srun"
    port = _free_port()
    cmd = [sys.executable, TRAIN, ddp_cfg, "--work-dir", work, "--launcher", "pytorch"]
    envs = [_env(SLURM_PROCID=r, SLURM_NTASKS=2, SLURM_LOCALID=r, SLURM_JOB_NODELIST="localhost",
                 SLURM_JOB_ID=7, MASTER_PORT=port) for r in (0, 1)]
    _run_all([cmd, cmd], envs, tmp_path)
    got = _weights(work)
    for k, v in ref.items():
        torch.testing.assert_close(got[k], v, rtol=0, atol=0, msg=k)


@pytest.mark.parametrize("nodelist, host", [
    ("gpu[03-05,09],cpu1", "gpu03"), ("node7", "node7"), ("a-b[1-2]", "a-b1"), ("n[010,2]", "n010"),
    ("x1,x2", "x1"),
])
def test_first_host_of_a_slurm_node_list(nodelist, host):
    assert first_host(nodelist) == host


def test_slurm_env_maps_to_torchrun_variables():
    env = {"SLURM_PROCID": "5", "SLURM_NTASKS": "8", "SLURM_LOCALID": "1", "SLURM_JOB_NODELIST": "gpu[12-15]",
           "SLURM_JOB_ID": "123456"}
    assert slurm_env(env) == {"RANK": "5", "WORLD_SIZE": "8", "LOCAL_RANK": "1", "MASTER_ADDR": "gpu12",
                              "MASTER_PORT": str(20000 + 123456 % 20000)}
    assert slurm_env({**env, "MASTER_ADDR": "head", "MASTER_PORT": "1234"})["MASTER_ADDR"] == "head"
    with pytest.raises(ConfigError, match="without SLURM_LOCALID"):
        slurm_env({"SLURM_PROCID": "0", "SLURM_NTASKS": "1"})
