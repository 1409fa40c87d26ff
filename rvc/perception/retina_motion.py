"""Image motion of the retina since the procedure started (goal re-registration).

The goal is a pixel the surgeon clicked on a vein.  When the eye moves under the
microscope (breathing), the microscope is bumped or its magnification changes, the
vein moves in the image and the clicked pixel no longer marks it.  The retina's
motion is a similarity transform (scale, rotation, shift) from the frame at Start
to the current frame, fitted with RANSAC (OpenCV ``estimateAffinePartial2D``) to
point correspondences of both, grey and halved: the texture and the vessels give the
points, the thin needle's few are outliers.  The goal the servo aims at is the
clicked pixel carried through that transform.  Measured against the Start frame,
not frame to frame, so the estimate does not drift.

The correspondences come from pyramidal Lucas-Kanade (OpenCV ``calcOpticalFlowPyrLK``):
the Start frame's corners tracked into the current frame from where the last
transform put them, on high-passed images (the light pipe's wandering spot and the
focus changing under breathing otherwise bias the fit).  Where too few of them
agree (the first frame after a zoom or a bump too large for the pyramid, nothing
to track), ORB feature matches, which need no prior, give the transform instead.
(Phase correlation, used before both, measures a shift only: after a zoom it kept the
goal on the old pixel, and a fault run landed 180 um from the vein and cut the retina.
ORB alone, session 31's: 2.7 ms a frame and 0.58 px median error under the breathing
scenario, against Lucas-Kanade's 1.1 ms and 0.04 px, session 32.)  Lucas-Kanade's points are
sub-pixel, their RANSAC tolerance 0.5 px, so that the needle's slowly moving corners fall out (at
2 px the goal moved 0.03-0.05 px median over recorded procedures of a still eye, at 0.5 px 0.01-0.03).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

SCALE = 0.5  # points on the halved frame
FEATURES = 500  # ORB features (the fallback)
CORNERS = 300  # Start-frame corners tracked by Lucas-Kanade
HIGHPASS_SIGMA = 3.0  # halved px: the blur taken off the images Lucas-Kanade tracks on
LK_WINDOW = (15, 15)
LK_LEVELS = 2  # pyramid levels above the halved frame: about 30 halved px of motion from the prediction
MIN_TRACKED_SHARE = 0.5  # of the corners agreeing with the fit, below which ORB matching decides
RANSAC_PX = 2.0  # reprojection tolerance, full-resolution px (ORB keypoints)
LK_RANSAC_PX = 0.5  # ... of the sub-pixel Lucas-Kanade points


@dataclass(frozen=True)
class RetinaTransform:
    M: np.ndarray  # 2 x 3, full-resolution px: where a Start-frame pixel is now
    inliers: int  # point correspondences that agree with it (few: not trustworthy)

    def apply(self, px) -> tuple[float, float]:
        u, v = self.M @ np.array([float(px[0]), float(px[1]), 1.0])
        return float(u), float(v)

    @property
    def scale(self) -> float:
        return float(np.hypot(self.M[0, 0], self.M[1, 0]))


NO_MOTION = RetinaTransform(np.eye(2, 3), 0)


def _gray_small(image: np.ndarray) -> np.ndarray:
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    return cv2.resize(gray, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_AREA)


def _highpass(gray: np.ndarray) -> np.ndarray:
    return cv2.addWeighted(gray, 1.0, cv2.GaussianBlur(gray, (0, 0), HIGHPASS_SIGMA), -1.0, 128.0)


def _fit(src: np.ndarray, dst: np.ndarray, tolerance_px: float) -> RetinaTransform:
    """The similarity taking ``src`` to ``dst`` (full-resolution px), RANSAC."""
    if len(src) < 3:
        return NO_MOTION
    M, inliers = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=tolerance_px)
    return NO_MOTION if M is None else RetinaTransform(M, int(inliers.sum()))


class RetinaMotion:
    def __init__(self, reference: np.ndarray):
        self._shape = reference.shape[:2]
        gray = _gray_small(reference)
        self._ref = _highpass(gray)
        corners = cv2.goodFeaturesToTrack(self._ref, CORNERS, 0.01, 6, blockSize=5)
        self._corners = np.zeros((0, 1, 2), np.float32) if corners is None else corners
        self._orb = cv2.ORB_create(nfeatures=FEATURES, fastThreshold=10, edgeThreshold=15, patchSize=15)
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
        kp, self._desc = self._orb.detectAndCompute(gray, None)
        self._pts = np.float32([k.pt for k in kp]) / SCALE
        self._last = np.eye(2, 3)  # the last transform found: where Lucas-Kanade starts from

    def transform(self, image: np.ndarray) -> RetinaTransform:
        """The retina's image motion from the reference frame to ``image`` (identity with 0 inliers
        when there is nothing to match)."""
        if image.shape[:2] != self._shape:
            raise ValueError(f"frame size {image.shape[:2]} differs from the reference frame's {self._shape}")
        gray = _gray_small(image)
        m = self._track(gray)
        if m.inliers < MIN_TRACKED_SHARE * max(len(self._corners), 1):  # no corners at all: ORB too
            m = self._match(gray)
        if m.inliers:
            self._last = m.M
        return m

    def _track(self, gray: np.ndarray) -> RetinaTransform:
        """Lucas-Kanade: the Start frame's corners tracked from where the last transform puts them."""
        if not len(self._corners):
            return NO_MOTION
        guess = (cv2.transform(self._corners / SCALE, self._last) * SCALE).astype(np.float32)
        found, status, _ = cv2.calcOpticalFlowPyrLK(self._ref, _highpass(gray), self._corners, guess, winSize=LK_WINDOW,
                                                    maxLevel=LK_LEVELS, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        ok = status.ravel() == 1
        return _fit(self._corners[ok] / SCALE, found[ok] / SCALE, LK_RANSAC_PX)

    def _match(self, gray: np.ndarray) -> RetinaTransform:
        """ORB feature matches (cross-checked), which need no prior."""
        kp, desc = self._orb.detectAndCompute(gray, None)
        if desc is None or self._desc is None or len(kp) < 3:
            return NO_MOTION
        matches = self._matcher.match(self._desc, desc)
        src = self._pts[[m.queryIdx for m in matches]]
        dst = np.float32([kp[m.trainIdx].pt for m in matches]) / SCALE
        return _fit(src, dst, RANSAC_PX)


def image_jump_px(M_before: np.ndarray, M_now: np.ndarray, px) -> float:
    """How far the image moved at pixel ``px`` between two retina transforms (2 x 3, each from the
    frame at Start): the Start-frame point seen at ``px`` before, mapped through the newer one."""
    start_px = cv2.invertAffineTransform(np.asarray(M_before, float)) @ [float(px[0]), float(px[1]), 1.0]
    return float(np.hypot(*(np.asarray(M_now, float) @ [*start_px, 1.0] - np.asarray(px, float)[:2])))
