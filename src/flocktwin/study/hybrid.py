"""Training the hybrid twin's residual: the code lives in :mod:`flocktwin.twin.training`
(so the cloud's weekly retraining can use it: the cloud may not import ``study``); its
public names are re-exported here for the studies."""

from flocktwin.twin.training import (
    BOUNDS,
    DATA_REL,
    DATA_SCALE,
    LAG_H,
    LAMBDA,
    OUT_SCALE,
    TorchTwin,
    TrainResult,
    Windows,
    _torch,
    build_module,
    export,
    export_onnx,
    lag_context,
    make_windows,
    physics_penalty,
    standardisation,
    start_state,
    train_residual,
    validation_split,
)

__all__ = [
    "BOUNDS",
    "DATA_REL",
    "DATA_SCALE",
    "LAG_H",
    "LAMBDA",
    "OUT_SCALE",
    "TorchTwin",
    "TrainResult",
    "Windows",
    "_torch",
    "build_module",
    "export",
    "export_onnx",
    "lag_context",
    "make_windows",
    "physics_penalty",
    "standardisation",
    "start_state",
    "train_residual",
    "validation_split",
]
