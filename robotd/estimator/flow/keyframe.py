"""The default estimator: keyframe-anchored pyramidal Lucas–Kanade with robust SE(2) motion on the floor.

Each keyframe's Shi-Tomasi features are tracked from the keyframe image straight into every new frame (not
frame to frame), starting from where their pixel velocity predicts them, so a frame's error does not carry
into the next: drift grows once per keyframe, and only the fit of the frame that becomes the next keyframe stays
in the chain. So that frame (known in advance from the predicted travel and rotation) tracks every feature of
the keyframe (max_features), placed by the predicted motion, and weights them by how well they retrace
(forward–backward) with one robust reweighting; the frames between track only the strongest between_features.
A forward–backward check drops unreliable tracks; tracked pixels become floor points through the full camera
model, get moved to the middle-row time when the shutter rolls, and a RANSAC + least-squares fit gives the
planar motion since the keyframe with its covariance. A new keyframe is taken when the overlap, the inliers or
the rotation run out.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from robotd.estimator.camera_model import CameraModel
from robotd.estimator.flow.base import FlowStep, Pose2
from robotd.estimator.flow.curl import CurlGain, curl_regressor, tilt_turn
from robotd.estimator.flow.deform import FloorJacobians, Templates, bias, deformation, inverse2
from robotd.estimator.flow.flatfield import FlatField
from robotd.estimator.flow.motion import RigidRansac
from robotd.estimator.params import KeyframeParams
from robotd.estimator.se2 import between, compose, compose_jacobians

ZERO3 = np.zeros((3, 3))
GRID_OVERSAMPLE = 2  # grid cells per wanted feature: spread against strength
UPSTREAM = 0.85  # share of the image, on the side new floor enters from, where new features are detected
DETECT_HALF_ABOVE_PX = 400  # detect on a half-size image above this width: Shi-Tomasi costs 4× less
FULL_AHEAD = 0.95  # a frame predicted past this share of the travel or rotation limit is tracked in full
INDEPENDENT_TRACKS = 64  # tracks a fit's covariance counts as independent at most
QUALITY_INLIERS = 24  # inliers for a full inlier-count share of the quality (fewer on frames tracking the subset)


class _Later:
    """A covariance multiplied out when first needed, once (see _KeyframeStep)."""

    __slots__ = ("_make", "_value")

    def __init__(self, make) -> None:
        self._make, self._value = make, None

    def __call__(self) -> np.ndarray:
        if self._value is None:
            self._value, self._make = self._make(), None
        return self._value


def _maybe_later(name: str) -> property:
    key = "_later_" + name

    def get(self) -> np.ndarray:
        v = self.__dict__[key]
        return v() if isinstance(v, _Later) else v

    def put(self, v) -> None:
        self.__dict__[key] = v

    return property(get, put)


class _KeyframeStep(FlowStep):
    """A FlowStep whose cov and delta_cov may be given as _Later. The fused odometry reads neither, and their 3×3
    products cost about a fortieth of a frame: they are multiplied only when read, from the same arrays (which
    nothing changes in place), so they are the very bits the eager products were."""

    cov = _maybe_later("cov")
    delta_cov = _maybe_later("delta_cov")

    def __getstate__(self) -> dict:
        return {k: (v() if isinstance(v, _Later) else v) for k, v in self.__dict__.items()}


def floor_sight_mask(camera: CameraModel, scale: int, border_px: int, footprint_ratio: float,
                     floor: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """uint8 mask (at 1/scale resolution) of pixels that see the floor finely and sit away from the border; floor,
    if given, is camera.pixel_to_floor of the cells' centres, row by row (the image's pixels when scale is 1)."""
    h, w = camera.height // scale, camera.width // scale
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    centres = np.column_stack([(u.ravel() + 0.5) * scale - 0.5, (v.ravel() + 0.5) * scale - 0.5])
    p0 = camera.pixel_to_floor(centres) if floor is None else floor
    p1 = camera.pixel_to_floor(centres + (1.0, 0.0))
    p2 = camera.pixel_to_floor(centres + (0.0, 1.0))
    e1, e2 = p1 - p0, p2 - p0
    foot = np.sqrt(np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]))  # square root of the pixel's floor area
    ok = np.isfinite(foot)
    finest = np.nanmin(foot[ok]) if ok.any() else 1.0
    ok &= foot <= footprint_ratio * finest
    mask = ok.reshape(h, w).astype(np.uint8) * 255
    b = math.ceil(border_px / scale)
    mask[:b, :] = 0
    mask[-b:, :] = 0
    mask[:, :b] = 0
    mask[:, -b:] = 0
    return mask


class KeyframeFlow:
    """Pure estimator: step(frame, t_ns) → FlowStep. No hardware, threads or I/O."""

    name = "keyframe"

    def __init__(self, camera: CameraModel, params: KeyframeParams | None = None, *, seed: int = 0) -> None:
        self.camera = camera
        self.p = p = params or KeyframeParams()
        self._mpp = camera.metres_per_pixel()
        self._win = (p.window_px, p.window_px)
        self._crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, p.lk_iterations, p.lk_epsilon_px)
        self._margin = p.window_px // 2 + 2
        self._crop_pad = p.window_px // 2 + 8  # window plus how far LK may walk from its starting guess
        # Tracks must keep their window this far inside the image: |p - centre| <= half_inner.
        self._centre = np.array([(camera.width - 1) / 2, (camera.height - 1) / 2], np.float32)
        self._half_inner = self._centre - self._margin
        self._max_travel_m = p.max_travel_frac * min(camera.width, camera.height) * self._mpp
        # Detect on a half-size image above 400 px: Shi-Tomasi costs ~4× less and LK refines at full size.
        self._scale = 2 if camera.width > DETECT_HALF_ABOVE_PX else 1
        # Features detected at full size sit on whole pixels: their floor points are looked up, not undistorted
        # anew at every keyframe (pixel_to_floor maps each point on its own, so these are its very values).
        self._floor_lut = None
        if self._scale == 1:
            v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
            self._floor_lut = camera.pixel_to_floor(np.column_stack([u.ravel(), v.ravel()]))
        self._mask = floor_sight_mask(camera, self._scale, self._margin + 2, p.footprint_ratio, self._floor_lut)
        self._mask_f = (self._mask > 0).astype(np.float32)
        self._jacobians = FloorJacobians(camera, self._floor_lut) if p.deformation_bias else None
        if self._floor_lut is not None:
            self._floor_lut = self._floor_lut.reshape(camera.height, camera.width, 2)
        bx, by, bw, bh = cv2.boundingRect(self._mask)
        self._mask_box = (bx, by, bx + bw, by + bh)
        self._ransac = RigidRansac(seed=seed)
        self._seed = seed
        self._flat = FlatField(camera.width, camera.height) if p.flat_field else None
        # The floor point at the image centre: how far the floor moved in the image, for the flat field.
        centre = camera.pixel_to_floor(self._centre[None, :].astype(np.float64))[0]
        self._centre_floor = (float(centre[0]), float(centre[1])) if np.isfinite(centre).all() else (0.0, 0.0)
        self.reset()

    # ---------------------------------------------------------------------------------------------------------
    def seed_velocity(self, vx: float, vy: float, yaw_rate: float) -> None:
        """Starts from a known motion (a restarted worker) so the first frames are tracked, not lost."""
        self._vel = (vx, vy, yaw_rate)

    def reset(self) -> None:
        self._kf_img: np.ndarray | None = None
        self._kf_pts = np.empty((0, 2), np.float32)
        self._kf_floor = np.empty((0, 2))
        self._kf_pose: Pose2 = (0.0, 0.0, 0.0)
        self._kf_cov = ZERO3.copy()
        self._kf_vel: Pose2 = (0.0, 0.0, 0.0)  # the velocity the keyframe's rows were moved to mid-row time by
        self._kf_raw = np.empty((0, 2))  # the keyframe features' floor points before that move
        self._kf_deform: tuple[Templates, np.ndarray] | None = None  # its templates' bias terms (deform.py)
        self._pts = np.empty((0, 2), np.float32)  # latest position of each keyframe feature
        self._pts_vel = np.empty((0, 2), np.float32)  # its pixel velocity, px/s
        self._alive = np.empty(0, bool)
        self._sub = np.empty(0, bool)  # the features tracked between keyframes
        self._sub_total = 0
        self._rel: Pose2 = (0.0, 0.0, 0.0)  # current pose in the keyframe
        self._rel_cov = ZERO3.copy()
        self._pose: Pose2 = (0.0, 0.0, 0.0)
        self._cov = ZERO3.copy()
        self._vel: Pose2 = (0.0, 0.0, 0.0)
        self._t_ns: int | None = None
        self._detect_wait = 0
        # The chassis' lean curls the fits: the curl's gain, learnt from what tilts leave in the renewals' residuals.
        self._curl = CurlGain(self.p.curl_gain_sigma, self.p.curl_turn_sigma_rad)
        self._fit_shape: tuple[float, float, float] | None = None  # the last fit's (tilt turn, centroid x, y)
        self._ransac = RigidRansac(seed=self._seed)
        if self._flat is not None:
            self._flat.reset()

    # ---------------------------------------------------------------------------------------------------------
    def _detect(self, frame: np.ndarray) -> np.ndarray:
        """Shi-Tomasi corners where the floor is seen best, preferring the side new floor comes from."""
        p, s = self.p, self._scale
        img = frame
        if s > 1:
            img = cv2.resize(frame, (frame.shape[1] // s, frame.shape[0] // s), interpolation=cv2.INTER_AREA)
        h, w = self._mask.shape
        x0, y0, x1, y1 = self._mask_box
        flow = self._pixel_flow_direction()
        if flow is not None:
            # Floor enters the image against the flow: corners there stay in view longest. Cutting the
            # image (rather than masking it) also spares Shi-Tomasi the part it would not use.
            if abs(flow[1]) >= abs(flow[0]):
                y0, y1 = (y0, min(y1, int(UPSTREAM * h))) if flow[1] > 0 else (max(y0, int((1 - UPSTREAM) * h)), y1)
            else:
                x0, x1 = (x0, min(x1, int(UPSTREAM * w))) if flow[0] > 0 else (max(x0, int((1 - UPSTREAM) * w)), x1)
        # The Shi-Tomasi response (the smaller eigenvalue of the structure tensor), and its best pixel in each
        # cell of a grid with about max_features cells: features spread over the whole region, which the
        # yaw estimate needs, for half of what cv2.goodFeaturesToTrack spends on sorting and spacing.
        if y1 - y0 < 8 or x1 - x0 < 8:
            return np.empty((0, 2), np.float32)  # (a tiny image, or a mask that leaves nothing): no features
        resp = cv2.cornerMinEigenVal(img[y0:y1, x0:x1], 3)
        resp *= self._mask_f[y0:y1, x0:x1]
        hh, ww = resp.shape
        cell = max(4, int(math.sqrt(hh * ww / (GRID_OVERSAMPLE * p.max_features))))
        gh, gw = hh // cell, ww // cell
        if gh == 0 or gw == 0:
            return np.empty((0, 2), np.float32)
        cells = resp[: gh * cell, : gw * cell].reshape(gh, cell, gw, cell).transpose(0, 2, 1, 3).reshape(gh * gw, -1)
        at = cells.argmax(axis=1)
        best = cells[np.arange(len(at)), at]
        order = np.argsort(-best)[: p.max_features]
        order = order[best[order] > max(p.quality_level * float(best[order[0]]), 0.0)]
        cy, cx = np.divmod(at[order], cell)
        gy, gx = np.divmod(order, gw)
        pts = np.column_stack([gx * cell + cx + x0, gy * cell + cy + y0]).astype(np.float32)
        if s > 1:
            pts = (pts + 0.5) * s - 0.5
        return pts.astype(np.float32)

    def _pixel_flow_direction(self) -> np.ndarray | None:
        live = self._alive & self._sub  # the rest have not been tracked since the keyframe
        if not live.any():
            return None
        v = self._pts_vel[live].mean(axis=0)
        n = float(np.hypot(v[0], v[1]))
        # Below ~2 px/s the direction means little (standing, or turning on the spot).
        return v / n if n > 2.0 else None

    def _pose_cov(self) -> np.ndarray:
        return self._cov() if isinstance(self._cov, _Later) else self._cov

    def _floor_of_detected(self, pts: np.ndarray) -> np.ndarray:
        """camera.pixel_to_floor of features _detect found (looked up where they sit on whole pixels)."""
        if self._floor_lut is None:
            return self.camera.pixel_to_floor(pts)
        at = pts.astype(np.intp)
        return self._floor_lut[at[:, 1], at[:, 0]]

    def _to_mid_row_time(self, pixels: np.ndarray, floor: np.ndarray, vel: Pose2) -> np.ndarray:
        """Moves floor points seen by rolling-shutter rows to where they were at the frame's (middle-row) time."""
        if self.camera.readout_s == 0.0:
            return floor
        dt = self.camera.row_time_offsets_s(pixels[:, 1])
        vx, vy, w = vel
        out = floor.copy()
        out[:, 0] += dt * (vx - w * floor[:, 1])
        out[:, 1] += dt * (vy + w * floor[:, 0])
        return out

    def _new_keyframe(self, frame: np.ndarray) -> None:
        """Makes frame the keyframe, with fresh features: live tracks carried over would chain their error
        through keyframes."""
        self._kf_pose, self._kf_cov = self._pose, self._pose_cov()
        self._rel, self._rel_cov = (0.0, 0.0, 0.0), ZERO3.copy()
        p = self.p
        pts = self._detect(frame)
        # Frames may be views of a ring buffer that is about to be overwritten; a corrected frame is our own.
        self._kf_img = frame if self._flat is not None else frame.copy()
        self._kf_pts = pts
        floor = self._floor_of_detected(pts)
        self._kf_floor = self._to_mid_row_time(pts, floor, self._vel)
        self._kf_vel, self._kf_raw, self._kf_deform = self._vel, floor, None
        self._pts = pts.copy()
        self._alive = np.isfinite(self._kf_floor[:, 0])
        # Between keyframes only the strongest features are tracked; all of them on the frame that becomes the
        # next keyframe, the only frame whose error stays in the chain.
        self._sub = np.zeros(len(pts), bool)
        self._sub[: p.between_features] = True
        self._sub_total = int(np.count_nonzero(self._sub & self._alive))
        # Each feature of the subset gets the pixel velocity the body velocity predicts (rotation and distortion
        # included); the rest are placed by the motion when they are tracked.
        self._pts_vel = np.zeros_like(pts)
        vx, vy, w = self._vel
        n = min(len(pts), p.between_features)
        if n and (abs(vx) + abs(vy) + abs(w)) > 0:
            eps = 0.01
            f = floor[:n]
            moved = f - eps * np.column_stack([vx - w * f[:, 1], vy + w * f[:, 0]])
            self._pts_vel[:n] = (self.camera.floor_to_pixel(moved) - pts[:n]) / eps
        self._detect_wait = 0 if len(pts) >= p.min_inliers else p.detect_retry_frames

    # LK's own error measure is not used, and asking for the windows' smallest eigenvalue in its place spares OpenCV a
    # pass over every window (about a tenth of the call). That pass also failed a track whose answer lies out of
    # the image it was given; such a track now fails the backward call instead, which starts from it.
    _LK_FLAGS = cv2.OPTFLOW_USE_INITIAL_FLOW | cv2.OPTFLOW_LK_GET_MIN_EIGENVALS

    def _track(self, frame: np.ndarray, idx: np.ndarray, guess: np.ndarray, levels: int) -> tuple[np.ndarray, ...]:
        """LK from the keyframe into frame for features idx from their guessed positions, and back:
        (positions, good, forward–backward disagreement)."""
        p0 = self._kf_pts[idx]
        h, w = frame.shape
        kf, cur = self._kf_img, frame
        if levels == 0:
            # Hand OpenCV only the rectangle the windows can reach: it differentiates the whole image it is
            # given, which costs more than the tracking itself. The pad keeps every window clear of the cut.
            pad = self._crop_pad
            both = np.concatenate((p0, guess))
            lo, hi = both.min(axis=0), both.max(axis=0)
            x0, y0 = max(int(lo[0]) - pad, 0), max(int(lo[1]) - pad, 0)
            x1, y1 = min(int(hi[0]) + pad + 2, w), min(int(hi[1]) + pad + 2, h)
            kf, cur = kf[y0:y1, x0:x1], cur[y0:y1, x0:x1]
            off = np.array([x0, y0], np.float32)
            p0, guess = p0 - off, guess - off
        else:
            guess = guess.copy()  # LK writes its answer into the guess; the caller may retry with it
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(
            kf, cur, p0, guess, winSize=self._win, maxLevel=levels, criteria=self._crit, flags=self._LK_FLAGS
        )
        back, st2, _ = cv2.calcOpticalFlowPyrLK(
            cur, kf, p1, p0.copy(), winSize=self._win, maxLevel=levels, criteria=self._crit, flags=self._LK_FLAGS
        )
        fb = np.abs(back - p0).max(axis=1)
        good = (st1 & st2).ravel().view(bool) & (fb < self.p.fb_threshold_px)  # status is 0/1 uint8: a view, no copy
        if levels == 0:
            p1 += off
        return p1, good & self._inside(p1), fb

    # ---------------------------------------------------------------------------------------------------------
    def step(self, frame: np.ndarray, t_ns: int) -> FlowStep:
        raw = frame
        if self._flat is not None:
            frame = self._flat.correct(raw)  # a new array, so the keyframe may keep it without a copy
        if self._kf_img is None or self._t_ns is None:
            self._t_ns = t_ns
            self._new_keyframe(frame)
            if self._flat is not None:
                self._flat.observe(raw, 0.0)
            return FlowStep(
                t_ns, self._pose, ZERO3.copy(), (0.0, 0.0, 0.0), ZERO3.copy(), self._vel, 0.0, False, keyframe=True
            )
        dt = (t_ns - self._t_ns) * 1e-9
        self._t_ns = t_ns
        p = self.p
        self._fit_shape = None
        prev_rel, prev_rel_cov = self._rel, self._rel_cov
        vx, vy, wz = self._vel
        predicted = compose(prev_rel, (vx * dt, vy * dt, wz * dt))

        # The frame that will become a keyframe is known before it is tracked (travel and rotation come from the
        # prediction, a frame's step is a small part of the limit): it gets every feature.
        full = (
            max(math.hypot(predicted[0], predicted[1]) / self._max_travel_m, abs(predicted[2]) / p.max_keyframe_yaw_rad)
            > FULL_AHEAD
        )
        fit, tracked, full = self._measure(frame, dt, predicted, full)
        if fit is not None:
            inliers = fit.count
            # Neighbouring tracks share much of their error (the same deformation, blur and light): the fit's
            # σ²(JᵀJ)⁻¹ would shrink as 1/n for any n, so at most INDEPENDENT_TRACKS are counted as independent.
            self._rel, self._rel_cov = fit.motion, fit.cov * max(1.0, inliers / INDEPENDENT_TRACKS)
            curl_x = curl_regressor(vx, wz, fit.motion)
            if self._curl.enabled and curl_x != 0.0:
                self._rel = self._curl.uncurl(self._rel, curl_x, self._fit_centre(fit))
                # The correction is as sure as the gain (counted afresh in each fit: the gain's error is common to
                # them all, so over many renewals this says less than it is).
                self._rel_cov[2, 2] += self._curl.variance * curl_x * curl_x  # (_rel_cov is this fit's own array)
            valid = True
            wanted = QUALITY_INLIERS if full else min(QUALITY_INLIERS, 0.75 * self._sub_total)
            quality = self._quality(inliers, tracked, fit.rms_m, wanted)
        else:
            # No measurement: carry on at the last velocity, with growing uncertainty.
            self._rel = predicted
            lin = (0.2 * abs(vx) * dt + 1e-4) ** 2
            self._rel_cov = prev_rel_cov + np.diag([lin, lin, (0.01 + 0.2 * abs(wz)) ** 2 * dt])
            valid, inliers, quality = False, 0, 0.0

        kf_pose, kf_cov, rel, rel_cov = self._kf_pose, self._kf_cov, self._rel, self._rel_cov

        def pose_cov() -> np.ndarray:
            ja, jb = compose_jacobians(kf_pose, rel)
            return ja @ kf_cov @ ja.T + jb @ rel_cov @ jb.T

        def increment_cov() -> np.ndarray:
            c, s = math.cos(prev_rel[2]), math.sin(prev_rel[2])
            rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
            # Both ends of the increment carry keyframe noise; adding them is the conservative bound.
            return rot @ (rel_cov + (prev_rel_cov if valid else ZERO3)) @ rot.T

        self._pose = compose(self._kf_pose, self._rel)
        self._cov = _Later(pose_cov)  # multiplied out if read, or when this frame becomes the keyframe
        delta = between(prev_rel, self._rel)
        if valid and dt > 0:
            a = p.velocity_smoothing
            self._vel = (
                a * vx + (1 - a) * delta[0] / dt,
                a * vy + (1 - a) * delta[1] / dt,
                a * wz + (1 - a) * delta[2] / dt,
            )

        travel = math.hypot(self._rel[0], self._rel[1])
        over = max(travel / self._max_travel_m, abs(self._rel[2]) / p.max_keyframe_yaw_rad)
        renew = (
            not valid
            or inliers < max(p.renew_min, p.renew_below * (len(self._kf_pts) if full else self._sub_total))
            # A frame tracked in full renews a little early rather than be tracked in full again; one that was not
            # (the prediction fell short of the limit) waits for the next one, unless the limit is well passed.
            or over > (FULL_AHEAD if full else 1.25)
        )
        if renew and valid and self._curl.enabled:
            # The renewal's fit stays in the chain: its tilt turn teaches the curl's gain, and the chain's heading takes
            # the new gain's correction for all the renewals before (a turn at the keyframe's end; left out of delta,
            # which stays this frame's own motion against the last).
            back = self._curl.learn(None if self._fit_shape is None else self._fit_shape[0], curl_x)
            if back:
                self._rel = (self._rel[0], self._rel[1], self._rel[2] - back)
                self._pose = compose(self._kf_pose, self._rel)
        measured_rel, measured_cov = self._rel, (self._rel_cov if valid else None)
        became_keyframe = False
        if renew:
            if self._detect_wait > 0 and not valid:
                self._detect_wait -= 1  # featureless floor: do not pay for a detection every frame
            else:
                if self._flat is not None and self._flat.commit():
                    # A newer illumination pattern starts with the new keyframe: the keyframe and every frame
                    # tracked against it are corrected by the same gain.
                    frame = self._flat.correct(raw)
                self._new_keyframe(frame)
                became_keyframe = True
        if self._flat is not None:
            cx, cy = self._centre_floor
            # Only a measured motion counts: a predicted one may be a robot that stopped on a blank floor.
            moved = math.hypot(delta[0] - delta[2] * cy, delta[1] + delta[2] * cx) / self._mpp if valid else 0.0
            self._flat.observe(raw, moved)
        return _KeyframeStep(
            t_ns,
            self._pose,
            self._cov,
            delta,
            _Later(increment_cov),
            self._vel,
            quality,
            valid,
            tracked,
            inliers,
            became_keyframe,
            measured_rel,
            measured_cov,
        )

    def _measure(self, frame: np.ndarray, dt: float, predicted: Pose2, full: bool):
        """Tracks the keyframe's live features into frame and fits the motion: (fit or None, tracked count, full).

        Unless full, only the subset tracked between keyframes; if that fit would renew the keyframe (too few
        inliers, or none), the rest are tracked too, since the frame is to become the keyframe. The subset's
        tracks start where their pixel velocity predicts them, the rest (not tracked since the keyframe) where
        the predicted or the subset's measured motion puts them."""
        p = self.p
        if not self._alive.any():
            return None, 0, full
        guess = self._pts + self._pts_vel * dt
        live = self._alive & self._sub & self._inside(guess)
        sub_fit = None
        if not full:
            idx = np.flatnonzero(live)
            sub_fit, ig, p1g, tracked = self._track_and_fit(frame, idx, guess, predicted, False)
            if sub_fit is not None and (
                sub_fit.count >= max(p.renew_min, p.renew_below * self._sub_total)
                or self._sub_total == len(self._kf_pts)
            ):
                self._keep(sub_fit, ig, p1g, live, dt)
                return sub_fit, tracked, False
        rest = np.flatnonzero(self._alive & ~self._sub)
        if len(rest):
            guess[rest] = self._project(rest, sub_fit.motion if sub_fit is not None else predicted)
            live |= self._alive & ~self._sub & self._inside(guess)
        idx = np.flatnonzero(live)
        fit, ig, p1g, tracked = self._track_and_fit(frame, idx, guess, predicted, True)
        if fit is None:
            self._alive[:] = False
            return None, tracked, True
        self._keep(fit, ig, p1g, live, dt)
        return fit, tracked, True

    def _inside(self, px: np.ndarray) -> np.ndarray:
        inside = np.abs(px - self._centre) <= self._half_inner
        return inside[:, 0] & inside[:, 1]

    def _project(self, idx: np.ndarray, motion: Pose2) -> np.ndarray:
        """Where keyframe features idx appear in the current frame if the base moved by motion since the
        keyframe; with a rolling shutter each row is moved on by the subset's mean pixel velocity over its
        time offset (good to a pixel, which is all a starting point for LK needs)."""
        tx, ty, yaw = motion
        c, s = math.cos(yaw), math.sin(yaw)
        d = self._kf_floor[idx] - (tx, ty)
        px = self.camera.floor_to_pixel(np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]]))
        if self.camera.readout_s > 0.0:
            live = self._alive & self._sub
            if live.any():
                px += self.camera.row_time_offsets_s(px[:, 1])[:, None] * self._pts_vel[live].mean(axis=0)
        return px.astype(np.float32)

    def _track_and_fit(self, frame: np.ndarray, idx: np.ndarray, guess: np.ndarray, predicted: Pose2, full: bool):
        """(fit or None, tracked feature indices, their positions, how many were tracked).

        Every track is retraced backwards (LK from a featureless frame converges anywhere; back it does not). On a
        frame that is to become a keyframe, whose error stays in the chain, the fit weights tracks by how well
        they retrace and is made robust to the inliers well off it; between keyframes a plain fit suffices."""
        p = self.p
        if len(idx) < p.min_inliers:
            return None, idx, None, 0
        g = guess[idx]
        p1, good, fb = self._track(frame, idx, g, 0)
        if np.count_nonzero(good) < p.min_inliers:
            p1, good, fb = self._track(frame, idx, g, p.recovery_levels)
        ig, p1g = idx[good], p1[good]
        tracked = len(ig)
        if tracked < p.min_inliers:
            return None, ig, p1g, tracked
        if full and p.deformation_bias:
            # Only the fits of frames tracked in full stay in the chain: the frames between are not worth the cost.
            b = self._unbiased_floor(frame, ig, p1g, predicted[2])
        else:
            b = self._to_mid_row_time(p1g, self.camera.pixel_to_floor(p1g), self._vel)
        weights, robust_m = None, 0.0
        if full:
            fb_g = fb[good].astype(np.float64)
            weights, robust_m = 1.0 / (fb_g * fb_g + p.fb_weight_px * p.fb_weight_px), p.robust_px * self._mpp
        fit = self._ransac.fit(
            self._kf_floor[ig],
            b,
            p.ransac_threshold_px * self._mpp,
            p.sigma_floor_px * self._mpp,
            guess=predicted,
            weights=weights,
            robust_m=robust_m,
        )
        if fit is None or fit.count < p.min_inliers:
            return None, ig, p1g, tracked
        if full and self._curl.enabled:
            self._fit_shape = tilt_turn(self._kf_floor[ig][fit.inliers], b[fit.inliers], fit.motion)
        return fit, ig, p1g, tracked

    def _unbiased_floor(self, frame: np.ndarray, ig: np.ndarray, px: np.ndarray, yaw: float) -> np.ndarray:
        """The floor points of tracks ig found at px, less the bias their templates' deformation and brightening
        give LK (deform.py): the keyframe's terms once per keyframe, the current end's Jacobians per frame."""
        if self._kf_deform is None:
            kf_jac = self._jacobians.at(self._kf_pts, self._kf_raw, self._kf_vel)
            self._kf_deform = (Templates(self._kf_img, self._kf_pts, self.p.window_px), inverse2(kf_jac))
        templates, kf_inv = self._kf_deform
        raw = self.camera.pixel_to_floor(px)
        floor = self._to_mid_row_time(px, raw, self._vel)
        jac = self._jacobians.at(px, raw, self._vel)
        d = bias(templates, ig, deformation(kf_inv[ig], jac, yaw), templates.brightening(ig, frame, px))
        # The bias is a tenth of a pixel: the floor point of px − d is the Jacobian's step from px's.
        return floor - (jac @ d[:, :, None])[:, :, 0]

    def _fit_centre(self, fit) -> tuple[float, float]:
        """Where the fit's inliers sit in the keyframe (the curl turns the fit about them), from its shape if known."""
        if self._fit_shape is not None:
            return self._fit_shape[1], self._fit_shape[2]
        return self._centre_floor

    def _keep(self, fit, ig: np.ndarray, p1g: np.ndarray, tried: np.ndarray, dt: float) -> None:
        """Inlier tracks live on with their pixel velocity for the next prediction, outliers are dropped, and
        live features not tried this frame stay (features of the subset that left the image are dropped)."""
        keep, new_pos = ig[fit.inliers], p1g[fit.inliers]
        self._pts_vel[keep] = (new_pos - self._pts[keep]) / max(dt, 1e-6)
        self._pts[keep] = new_pos
        self._alive &= ~(tried | self._sub)
        self._alive[keep] = True

    def _quality(self, inliers: int, tracked: int, rms_m: float, wanted: float = QUALITY_INLIERS) -> float:
        rms_px = rms_m / self._mpp
        count = min(1.0, inliers / wanted)
        share = inliers / max(tracked, 1)
        return float(count * share / (1.0 + (rms_px / 0.25) ** 2))
