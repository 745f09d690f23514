"""emqa models: one part of the paper per module (see docs/models.md)."""

from models.baselines import (
    EgoBuffer,
    EgoBufferConfig,
    EgoBufferMode,
    EgoSemSegMap,
    LangOnly,
    LangOnlyConfig,
    smnet_decoder_answer,
    stitch_chunks,
)
from models.encoder import EncoderConfig, RGBDEncoder
from models.lingunet import LingUNet, LingUNetConfig
from models.losses import masked_cross_entropy, prior_bias, sigmoid_focal_loss
from models.memory import MemoryConfig, SceneMemory, SceneMemoryModel
from models.pipeline import Frames, OutputSpace, Pipeline, PipelineConfig, egocentric_lookup
from models.projection import Projection, project
from models.question import (
    ParsedQuestion,
    QuestionConfig,
    QuestionEncoder,
    QuestionError,
    QuestionType,
    Tokenizer,
    parse_question,
)
from models.temporal import TemporalState, segment_frame_bounds

__all__ = [
    "EgoBuffer",
    "EgoBufferConfig",
    "EgoBufferMode",
    "EgoSemSegMap",
    "EncoderConfig",
    "Frames",
    "LangOnly",
    "LangOnlyConfig",
    "LingUNet",
    "LingUNetConfig",
    "MemoryConfig",
    "OutputSpace",
    "ParsedQuestion",
    "Pipeline",
    "PipelineConfig",
    "Projection",
    "QuestionConfig",
    "QuestionEncoder",
    "QuestionError",
    "QuestionType",
    "RGBDEncoder",
    "SceneMemory",
    "SceneMemoryModel",
    "TemporalState",
    "Tokenizer",
    "egocentric_lookup",
    "masked_cross_entropy",
    "parse_question",
    "prior_bias",
    "project",
    "segment_frame_bounds",
    "sigmoid_focal_loss",
    "smnet_decoder_answer",
    "stitch_chunks",
]
