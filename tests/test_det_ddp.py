"""Training with DDP on the CPU (gloo, two processes under torchrun), inside a loopback-only network namespace."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import REPO, netns_problem
from tests.test_det_train import make_squares


def test_two_process_ddp_training_on_cpu(tmp_path):
    problem = netns_problem()
    if problem:
        pytest.skip(problem)
    data = make_squares(tmp_path / "data", n=8, size=64)
    run = tmp_path / "run"
    train = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
             "--master_port", "29531", "-m", "activescrew.cli", "train", "--data", str(data), "--epochs", "2",
             "--batch", "4", "--img-size", "64", "--out", str(run), "--precision", "fp32", "--device", "cpu",
             "--multiscale-range", "0", "--no-progress", "--val-fraction", "0.25", "--threads", "1"]
    proc = subprocess.run(["unshare", "-n", "sh", "-c", 'ip link set lo up && exec "$0" "$@"', *train],
                          capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("run folder:") == 1  # only rank 0 reports
    rows = (run / "metrics.csv").read_text().strip().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2"]

    import torch

    from activescrew.detection.checkpoint import load_checkpoint

    model, meta = load_checkpoint(run / "last")
    assert meta["train_config"]["batch_size"] == 4
    with torch.no_grad():
        out = model.eval()(torch.rand(1, 3, 64, 64) * 255)
    assert out.shape[-1] == 7 and bool(np.isfinite(out.numpy()).all())
