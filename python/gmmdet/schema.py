"""The gmmdet message contract in ctypes and numpy (docs/schema.md, schema version 1).

tests/service/ipc_schema.rs checks these against the Rust types and the C header.
"""

from __future__ import annotations

import ctypes
import enum
from typing import Any, Final

import numpy as np

SCHEMA_VERSION: Final = 1


class Head(enum.IntEnum):
    """A detector's classification head: its value is `LogitBatchHeader.head` on the wire
    (docs/schema.md), its lower-case name the model file's ``"head"`` metadata.

    N known classes: a softmax head's logit vector is the N known-class logits then the
    background logit (D = N + 1, background last), a sigmoid head's the N logits (D = N).
    """

    SOFTMAX = 0
    SIGMOID = 1

    # The wire value, on every Python version (3.10's IntEnum would print "Head.SOFTMAX").
    __str__ = int.__repr__
    __format__ = int.__format__

    @classmethod
    def parse(cls, value: HeadLike) -> Head:
        """A `Head` from a `Head`, its wire value (0, 1) or its name ("softmax", "sigmoid", any
        case): the spellings gmmdet's public API has taken."""
        if isinstance(value, str):
            try:
                return cls[value.upper()]
            except KeyError:
                raise ValueError(f"head must be 'softmax' or 'sigmoid', got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"head must be a Head, 0, 1, 'softmax' or 'sigmoid', got {value!r}")
        try:
            return cls(value)
        except ValueError:
            raise ValueError(f"head must be 0 (softmax) or 1 (sigmoid), got {value}") from None

    @property
    def label(self) -> str:
        """The name a model file records: "softmax" or "sigmoid"."""
        return self.name.lower()

    def known_classes(self, logit_dim: int) -> int:
        """N for a logit vector of `logit_dim` values."""
        return logit_dim - 1 if self is Head.SOFTMAX else logit_dim

    def logit_dim(self, known_classes: int) -> int:
        """D for `known_classes` known classes."""
        return known_classes + 1 if self is Head.SOFTMAX else known_classes


HeadLike = Head | int | str
"""What a public argument ``head`` takes: a `Head`, or its older spellings (the wire value, the
model file's name)."""

# The wire constants under their C and Rust names (the same values as `Head`).
HEAD_SOFTMAX: Final = Head.SOFTMAX
HEAD_SIGMOID: Final = Head.SIGMOID

ACCEPT = 1
INVALID_INPUT = 2
DIM_MISMATCH = 4
CLASS_DISAGREES = 8

BATCH_DIM_MISMATCH = 1
BATCH_HEAD_MISMATCH = 2
BATCH_MALFORMED = 4
BATCH_VERSION_MISMATCH = 8
BATCH_NO_THRESHOLD = 16

MAX_DETECTIONS = 65536
MAX_DIM = 4096  # the scorer's largest logit dimension (MAX_DIM in crates/gmmdet-core/src/kernel/mod.rs)
META_WORDS = 6
VERDICT_WORDS = 4


class Word(ctypes.Structure):
    """The element type of both payload slices."""

    _fields_ = [("bits", ctypes.c_uint32)]

    @staticmethod
    def type_name() -> str:
        return "gmmdet::Word"


class LogitBatchHeader(ctypes.Structure):
    _fields_ = [
        ("schema_version", ctypes.c_uint32),
        ("head", ctypes.c_uint32),
        ("detector_id", ctypes.c_uint64),
        ("frame_id", ctypes.c_uint64),
        ("capture_ns", ctypes.c_uint64),
        ("publish_ns", ctypes.c_uint64),
        ("num_detections", ctypes.c_uint32),
        ("logit_dim", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "gmmdet::LogitBatchHeader"


class DetectionMeta(ctypes.Structure):
    _fields_ = [
        ("x1", ctypes.c_float),
        ("y1", ctypes.c_float),
        ("x2", ctypes.c_float),
        ("y2", ctypes.c_float),
        ("score", ctypes.c_float),
        ("label", ctypes.c_uint32),
    ]


class Verdict(ctypes.Structure):
    _fields_ = [
        ("max_log_likelihood", ctypes.c_float),
        ("best_class", ctypes.c_uint32),
        ("predicted_class", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
    ]


class VerdictBatchHeader(ctypes.Structure):
    _fields_ = [
        ("schema_version", ctypes.c_uint32),
        ("batch_flags", ctypes.c_uint32),
        ("detector_id", ctypes.c_uint64),
        ("frame_id", ctypes.c_uint64),
        ("model_id", ctypes.c_uint64),
        ("scorer_id", ctypes.c_uint64),
        ("sequence", ctypes.c_uint64),
        ("capture_ns", ctypes.c_uint64),
        ("detector_publish_ns", ctypes.c_uint64),
        ("receive_ns", ctypes.c_uint64),
        ("publish_ns", ctypes.c_uint64),
        ("num_detections", ctypes.c_uint32),
        ("num_rejected", ctypes.c_uint32),
        ("num_invalid", ctypes.c_uint32),
        ("num_classes", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "gmmdet::VerdictBatchHeader"


def _dtype(struct: Any) -> np.dtype:
    """The numpy structured dtype with the same fields and offsets as a ctypes record."""
    kinds = {ctypes.c_float: "<f4", ctypes.c_uint32: "<u4", ctypes.c_uint64: "<u8"}
    return np.dtype(
        {
            "names": [n for n, _ in struct._fields_],
            "formats": [kinds[t] for _, t in struct._fields_],
            "offsets": [getattr(struct, n).offset for n, _ in struct._fields_],
            "itemsize": ctypes.sizeof(struct),
        }
    )


DETECTION_META_DTYPE = _dtype(DetectionMeta)
VERDICT_DTYPE = _dtype(Verdict)

ALL_TYPES = [Word, LogitBatchHeader, DetectionMeta, Verdict, VerdictBatchHeader]
