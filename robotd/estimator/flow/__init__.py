"""Flow estimators: the default keyframe LK + SE(2) method, the paper's ksigma method, a plain OpenCV baseline."""

from __future__ import annotations

from robotd.estimator.camera_model import CameraModel
from robotd.estimator.flow.base import FlowEstimator, FlowStep
from robotd.estimator.flow.keyframe import KeyframeFlow, KeyframeParams
from robotd.estimator.flow.meanflow import BASELINE, KSIGMA, MeanFlow
from robotd.estimator.params import ESTIMATORS


def make_estimator(name: str, camera: CameraModel, params: KeyframeParams | None = None) -> FlowEstimator:
    """The estimator called `name` for this camera."""
    if name == "keyframe":
        return KeyframeFlow(camera, params)
    if name == "ksigma":
        return MeanFlow(camera, KSIGMA, "ksigma")
    if name == "baseline":
        return MeanFlow(camera, BASELINE, "baseline")
    raise ValueError(f"unknown estimator {name!r}; choose from {', '.join(ESTIMATORS)}")


__all__ = ["ESTIMATORS", "FlowEstimator", "FlowStep", "KeyframeFlow", "KeyframeParams", "make_estimator"]
