"""CUDA paths (AMP, device placement); skipped without a GPU."""

import pytest

torch = pytest.importorskip("torch", reason="the trainer's tests need the `train` extra (torch, torchvision, faiss)")

from pathlib import Path  # noqa: E402

from click.testing import CliRunner  # noqa: E402

from evvpr.cli import main  # noqa: E402

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")]
TINY = str(Path(__file__).resolve().parents[2] / "pipelines" / "tiny.toml")


def test_fast_est_on_cuda_matches_cpu():
    from evvpr.batch import EventBatch
    from evvpr.representations import EST

    from .test_representations import random_events

    batch = EventBatch(random_events(50_000, 2, 32, 24), 2)
    torch.manual_seed(0)
    est = EST((32, 24), 9, init="random")
    cpu = est(batch)
    gpu = est.cuda()(batch.to("cuda")).cpu()
    torch.testing.assert_close(gpu, cpu, atol=1e-4, rtol=1e-4)


def test_train_and_eval_on_cuda_with_amp(tiny_shards, tmp_path):
    out = tmp_path / "run"
    r = CliRunner().invoke(main, ["train", str(tiny_shards), "--out", str(out), "--config", TINY, "--device", "cuda",
                                  "-q", "--set", "train.max_steps=3", "--set", "train.amp=true"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(main, ["eval", str(out), str(tiny_shards), "--device", "cuda", "-q"])
    assert r.exit_code == 0, r.output
