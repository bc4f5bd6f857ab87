"""neurit-train --init: a fine-tune starts from the given weights and their normalisation."""
import json
import shutil

import numpy as np
import pytest
import torch

from export.data import DataError
from export.train import Trainer, TrainingRun, build_parser
from export.train import main as train_main


def trainer(*argv: str) -> Trainer:
    return Trainer(TrainingRun.from_args(build_parser().parse_args(list(argv))))


def test_the_first_loss_is_the_source_models_on_the_same_batch(tiny_run, tiny_dataset, tmp_path):
    source_dir = tmp_path / "source"
    shutil.copytree(tiny_run, source_dir)
    source = trainer("--data", str(tiny_dataset), "--config", "tiny", "--out", str(source_dir), "--resume")
    tuned = trainer("--data", str(tiny_dataset), "--config", "tiny", "--out", str(tmp_path / "ft"),
                    "--init", str(source_dir / "last.pt"), "--seed", "5")
    checkpoint = torch.load(source_dir / "last.pt", map_location="cpu", weights_only=False)
    for key, value in checkpoint["model"].items():
        assert torch.equal(tuned.model.state_dict()[key], value), key
    np.testing.assert_array_equal(tuned.spec.mean, np.asarray(checkpoint["feature_spec"]["normalisation"]["mean"]))
    batch = tuned.batcher.next()
    source.model.eval()
    tuned.model.eval()
    with torch.no_grad():
        expected, _, _ = source.losses(batch)
        first, _, _ = tuned.losses(batch)
    torch.testing.assert_close(first, expected)
    # and a network that starts from scratch does not score the same
    scratch = trainer("--data", str(tiny_dataset), "--config", "tiny", "--out", str(tmp_path / "scratch"), "--seed", "5")
    scratch.model.eval()
    with torch.no_grad():
        assert not torch.allclose(scratch.losses(batch)[0], expected)


def test_init_refuses_another_configuration_or_a_bundle(tiny_run, tiny_bundle, tiny_dataset, tmp_path):
    with pytest.raises(DataError, match=r"trained as tiny .*--config small"):
        trainer("--data", str(tiny_dataset), "--config", "small", "--out", str(tmp_path / "a"), "--init", str(tiny_run / "best.pt"))
    with pytest.raises(DataError, match="pass the checkpoint it was exported from"):
        trainer("--data", str(tiny_dataset), "--config", "tiny", "--out", str(tmp_path / "b"), "--init", str(tiny_bundle))
    with pytest.raises(DataError, match=r"differ in \{'channels': \(9, 6\)\}"):
        trainer("--data", str(tiny_dataset), "--config", "tiny", "--out", str(tmp_path / "c"), "--no-magnetometer",
                "--init", str(tiny_run / "best.pt"))


def test_a_fine_tune_run_records_where_it_started(tiny_run, tiny_dataset, tmp_path):
    out = tmp_path / "ft"
    assert train_main(["--data", str(tiny_dataset), "--config", "tiny", "--out", str(out), "--epochs", "1",
                       "--init", str(tiny_run / "best.pt")]) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["init"]["checkpoint"] == str(tiny_run / "best.pt")
    assert torch.load(out / "best.pt", map_location="cpu", weights_only=False)["init"] == run["init"]


def test_a_shipped_fine_tuning_checkpoint_starts_the_same_run_without_the_optimiser(tiny_run, tiny_dataset, tmp_path):
    from export.onnx_export import write_fine_tuning_checkpoint

    shipped = write_fine_tuning_checkpoint(tiny_run / "best.pt", tmp_path / "tiny.pt")
    assert shipped.stat().st_size < 0.6 * (tiny_run / "best.pt").stat().st_size
    assert "optimizer" not in torch.load(shipped, map_location="cpu", weights_only=False)
    full = trainer("--data", str(tiny_dataset), "--config", "tiny", "--out", str(tmp_path / "a"), "--init", str(tiny_run / "best.pt"))
    lean = trainer("--data", str(tiny_dataset), "--config", "tiny", "--out", str(tmp_path / "b"), "--init", str(shipped))
    for key, value in full.model.state_dict().items():
        assert torch.equal(lean.model.state_dict()[key], value), key
    np.testing.assert_array_equal(lean.spec.mean, full.spec.mean)
