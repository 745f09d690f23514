"""The service's settings: one object built in ``main()`` and passed to ``create_app``."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, field_validator

from models.device import check_device_spec
from models.pipeline import CudaPrecision

__all__ = ["DEFAULT_WEIGHTS_DIR", "ModelPreset", "Settings"]

DEFAULT_WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"


class ModelPreset(StrEnum):
    """Sizes of the untrained models used when no weights are present (``tiny``: tests)."""

    DEFAULT = "default"
    TINY = "tiny"


class Settings(BaseModel):
    """Everything the service is configured by; frozen and strict."""

    model_config = ConfigDict(frozen=True, strict=True, extra="forbid")

    data_dir: Path = Path("data")
    weights_dir: Path = DEFAULT_WEIGHTS_DIR
    # without trained weights in weights_dir: untrained models (True) or `WeightsMissing`
    allow_untrained: bool = False
    random_init_seed: int = 0
    random_init_preset: ModelPreset = ModelPreset.DEFAULT
    max_part_bytes: int = Field(default=2 << 30, gt=0)
    max_json_bytes: int = Field(default=64 << 10, gt=0)
    body_idle_timeout_s: float = Field(default=30.0, gt=0)
    frame_tolerance_s: float = Field(default=0.02, gt=0)  # depth/pose to colour, see NOTES
    # poses interpolated between neighbours at most this far apart (10 Hz odometry / tf)
    max_pose_gap_s: float = Field(default=0.1, gt=0, le=0.5)
    memory_cache_bytes: int = Field(default=1 << 30, ge=0)
    ingest_workers: int = Field(default=2, ge=1)
    ingest_batch_frames: int = Field(default=16, ge=1)
    # ingest threads' nice increment: questions first (0: the same priority as requests)
    ingest_nice: int = Field(default=10, ge=0, le=19)
    # sys.setswitchinterval of `emqa serve` (the process's, so set there, not by create_app)
    switch_interval_ms: float = Field(default=0.5, gt=0, le=100)
    # None: the threshold calibrated with the weights (pipeline.json answer_threshold)
    answer_threshold: float | None = Field(default=None, gt=0, lt=1)
    # the egocentric masks' threshold; None: answer_threshold if given, else the one calibrated
    # with the weights (pipeline.json egocentric_threshold, else answer_threshold)
    egocentric_threshold: float | None = Field(default=None, gt=0, lt=1)
    min_instance_cells: int = Field(default=100, ge=1)  # 0.04 m² at 2 cm: no specks
    max_instances: int = Field(default=32, ge=1)
    max_egocentric_frames: int = Field(default=4, ge=1)
    max_page_size: int = Field(default=100, ge=1)
    keys_file: Path | None = None  # None: the embedded single-user mode (service/auth.py)
    max_pending_asks: int = Field(default=64, ge=1)  # more waiting questions answer 503
    max_frames_per_tour: int = Field(default=100_000, ge=1)
    max_image_pixels: int = Field(default=1920 * 1080, ge=1)
    verify_parts_on_start: bool = True  # SHA-256 of every stored part at start (~1 GB/s)
    header_timeout_s: float = Field(default=10.0, gt=0)  # request line + headers (slowloris)
    # where the models run: auto | cpu | cuda | cuda:N (`models.device`); `emqa serve
    # --device` defaults to auto, a Settings built in code to the CPU (tests, tools)
    device: str = "cpu"
    cuda_precision: CudaPrecision = CudaPrecision.BF16  # the fast path's autocast on CUDA

    @field_validator("device")
    @classmethod
    def _device_form(cls, v: str) -> str:
        return check_device_spec(v)
