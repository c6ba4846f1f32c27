"""config.yaml: pydantic models (frozen, unknown keys rejected) and load() → Config or ConfigError.

This holds what the estimator needs today; the daemon's sections (camera driver, encoder, illuminator, worker)
join it with the daemon.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from robotd.errors import ConfigError
from robotd.flow.keyframe import KeyframeParams


class _Strict(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class KeyframeSection(_Strict):
    """Tuning of the default estimator; the defaults are what the benchmarks in the README measured."""

    max_features: int = Field(KeyframeParams.max_features, ge=8, le=500)
    min_inliers: int = Field(KeyframeParams.min_inliers, ge=3)
    renew_below: float = Field(KeyframeParams.renew_below, gt=0, lt=1)
    renew_min: int = Field(KeyframeParams.renew_min, ge=3)
    max_keyframe_yaw_rad: float = Field(KeyframeParams.max_keyframe_yaw_rad, gt=0, le=0.6)
    max_travel_frac: float = Field(KeyframeParams.max_travel_frac, gt=0, le=1)
    window_px: int = Field(KeyframeParams.window_px, ge=5, le=41)
    quality_level: float = Field(KeyframeParams.quality_level, gt=0, lt=1)
    fb_threshold_px: float = Field(KeyframeParams.fb_threshold_px, gt=0)
    ransac_threshold_px: float = Field(KeyframeParams.ransac_threshold_px, gt=0)
    recovery_levels: int = Field(KeyframeParams.recovery_levels, ge=0, le=6)
    lk_iterations: int = Field(KeyframeParams.lk_iterations, ge=1, le=100)
    lk_epsilon_px: float = Field(KeyframeParams.lk_epsilon_px, gt=0)
    sigma_floor_px: float = Field(KeyframeParams.sigma_floor_px, gt=0)
    footprint_ratio: float = Field(KeyframeParams.footprint_ratio, ge=1)
    detect_retry_frames: int = Field(KeyframeParams.detect_retry_frames, ge=0)
    velocity_smoothing: float = Field(KeyframeParams.velocity_smoothing, ge=0, lt=1)
    flat_field: bool = KeyframeParams.flat_field

    def params(self) -> KeyframeParams:
        return KeyframeParams(**self.model_dump())


class EstimatorSection(_Strict):
    name: Literal["keyframe", "ksigma", "baseline"] = "keyframe"
    keyframe: KeyframeSection = KeyframeSection()


class Config(_Strict):
    robot_id: str = Field("robot1", pattern=r"^[A-Za-z0-9_-]+$", description="used in the Zenoh key robotd/<id>/…")
    estimator: EstimatorSection = EstimatorSection()
    # Passed to zenoh unchanged as its own configuration (peer/client mode, endpoints, TLS, access control).
    zenoh: dict[str, Any] = Field(default_factory=dict)


def _where(loc: tuple) -> str:
    return ".".join(str(p) for p in loc) or "(top level)"


def parse(doc: Any, source: str = "config") -> Config:
    """A Config from a parsed YAML document; ConfigError names the first offending key and why."""
    if doc is None:
        doc = {}
    if not isinstance(doc, dict):
        raise ConfigError(f"{source}: must be a YAML mapping of sections, not {type(doc).__name__}")
    try:
        return Config.model_validate(doc)
    except ValidationError as e:
        err = e.errors()[0]
        key = _where(err["loc"])
        if err["type"] == "extra_forbidden":
            raise ConfigError(f"{source}: unknown key '{key}'; check its spelling against config.yaml") from None
        raise ConfigError(f"{source}: '{key}': {err['msg']} (got {err.get('input')!r})") from None


def load(path: str | Path) -> Config:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read it ({e})") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise ConfigError(f"{path}: is not valid YAML{at}") from None
    return parse(doc, str(path))
