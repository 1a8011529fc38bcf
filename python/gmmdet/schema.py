"""The gmmdet message contract in ctypes and numpy (ipc_schemas/SCHEMA.md, schema version 1).

tests/ipc_schema.rs checks these against the Rust types and the C header.
"""

import ctypes

import numpy as np

SCHEMA_VERSION = 1

HEAD_SOFTMAX = 0
HEAD_SIGMOID = 1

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


def _dtype(struct):
    """The numpy structured dtype with the same fields and offsets as a ctypes record."""
    kinds = {ctypes.c_float: "<f4", ctypes.c_uint32: "<u4", ctypes.c_uint64: "<u8"}
    return np.dtype({
        "names": [n for n, _ in struct._fields_],
        "formats": [kinds[t] for _, t in struct._fields_],
        "offsets": [getattr(struct, n).offset for n, _ in struct._fields_],
        "itemsize": ctypes.sizeof(struct),
    })


DETECTION_META_DTYPE = _dtype(DetectionMeta)
VERDICT_DTYPE = _dtype(Verdict)

ALL_TYPES = [Word, LogitBatchHeader, DetectionMeta, Verdict, VerdictBatchHeader]
