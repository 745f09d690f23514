"""Training on a device: the encoder stage on ``--device`` (the tests' option), its checkpoint
the same kind of file wherever it was made."""

from __future__ import annotations

import torch

from tests.lab.test_train import _tiny_data


def test_the_encoder_stage_trains_on_the_device_and_saves_for_any(tmp_path, device) -> None:
    """test that the encoder stage trains on the device it is given, records it, writes a
    checkpoint that loads on the CPU and a resumable state that loads there, and that a
    stage trained already is skipped."""
    from lab.train import train
    from models.encoder import RGBDEncoder

    _tiny_data(tmp_path, 30, 20)
    out = tmp_path / "w"
    said: list[str] = []
    record = train(tmp_path / "data", out, ["encoder"], {"encoder": 0.1}, said.append,
                   device=str(device))  # fmt: skip
    enc = record["encoder"]
    assert enc["device"] == str(device) and "miou" in enc["val"]  # steps: as the budget allows
    back = RGBDEncoder.from_checkpoint(out / "encoder.safetensors")
    assert all(p.device.type == "cpu" for p in back.parameters())
    saved = torch.load(out / ".train" / "encoder.pt", weights_only=True, map_location="cpu")
    assert saved["step"] == enc["steps"]
    again = train(tmp_path / "data", out, ["encoder"], {"encoder": 0.1}, said.append,
                  restart=False, device="cpu")  # fmt: skip
    assert again["encoder"] == enc  # trained already: skipped, the record kept
    assert any("already trained" in s for s in said)
