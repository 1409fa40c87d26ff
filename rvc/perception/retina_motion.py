"""Image motion of the retina since the procedure started (goal re-registration).

The goal is a pixel the surgeon clicked on a vein.  When the eye moves under the
microscope (breathing), the microscope is bumped or its magnification changes, the
vein moves in the image and the clicked pixel no longer marks it.  The retina's
motion is a similarity transform (scale, rotation, shift) from the frame at Start
to the current frame, fitted with RANSAC (OpenCV ``estimateAffinePartial2D``) to
ORB feature matches of both, grey and halved: the texture and the vessels give the
features, the thin needle's few are outliers.  The goal the servo aims at is the
clicked pixel carried through that transform.  Measured against the Start frame,
not frame to frame, so the estimate does not drift.  (Phase correlation, used
before, measures a shift only: after a zoom it kept the goal on the old pixel, and
a fault run landed 180 um from the vein and cut the retina.)
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

SCALE = 0.5  # features on the halved frame
FEATURES = 500
RANSAC_PX = 2.0  # reprojection tolerance, full-resolution px


@dataclass(frozen=True)
class RetinaTransform:
    M: np.ndarray  # 2 x 3, full-resolution px: where a Start-frame pixel is now
    inliers: int  # feature matches that agree with it (few: not trustworthy)

    def apply(self, px) -> tuple[float, float]:
        u, v = self.M @ np.array([float(px[0]), float(px[1]), 1.0])
        return float(u), float(v)

    @property
    def scale(self) -> float:
        return float(np.hypot(self.M[0, 0], self.M[1, 0]))


def _features(orb, image: np.ndarray):
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    small = cv2.resize(gray, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_AREA)
    return orb.detectAndCompute(small, None)


class RetinaMotion:
    def __init__(self, reference: np.ndarray):
        self._shape = reference.shape[:2]
        self._orb = cv2.ORB_create(nfeatures=FEATURES, fastThreshold=10, edgeThreshold=15, patchSize=15)
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
        kp, self._desc = _features(self._orb, reference)
        self._pts = np.float32([k.pt for k in kp]) / SCALE

    def transform(self, image: np.ndarray) -> RetinaTransform:
        """The retina's image motion from the reference frame to ``image`` (identity with 0 inliers
        when there is nothing to match)."""
        if image.shape[:2] != self._shape:
            raise ValueError(f"frame size {image.shape[:2]} differs from the reference frame's {self._shape}")
        kp, desc = _features(self._orb, image)
        none = RetinaTransform(np.eye(2, 3), 0)
        if desc is None or self._desc is None or len(kp) < 3:
            return none
        matches = self._matcher.match(self._desc, desc)
        if len(matches) < 3:
            return none
        src = self._pts[[m.queryIdx for m in matches]]
        dst = np.float32([kp[m.trainIdx].pt for m in matches]) / SCALE
        M, inliers = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=RANSAC_PX)
        if M is None:
            return none
        return RetinaTransform(M, int(inliers.sum()))


def image_jump_px(M_before: np.ndarray, M_now: np.ndarray, px) -> float:
    """How far the image moved at pixel ``px`` between two retina transforms (2 x 3, each from the
    frame at Start): the Start-frame point seen at ``px`` before, mapped through the newer one."""
    start_px = cv2.invertAffineTransform(np.asarray(M_before, float)) @ [float(px[0]), float(px[1]), 1.0]
    return float(np.hypot(*(np.asarray(M_now, float) @ [*start_px, 1.0] - np.asarray(px, float)[:2])))
