"""Frame sequences: file loaders with validation, and the built-in synthetic sample."""

from tissue.data.loaders import CSV_COLUMNS, load_frames, validate_frames
from tissue.data.sample import (
    FIRST_FRAME,
    SAMPLE_FPS,
    SAMPLE_FRAMES,
    SAMPLE_LABEL,
    sample_sequence,
    sample_times,
)

__all__ = [
    "CSV_COLUMNS",
    "FIRST_FRAME",
    "SAMPLE_FPS",
    "SAMPLE_FRAMES",
    "SAMPLE_LABEL",
    "load_frames",
    "sample_sequence",
    "sample_times",
    "validate_frames",
]
