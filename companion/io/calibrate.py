"""``companion calibrate``: camera intrinsics from chessboard images with OpenCV.

``companion calibrate --images DIR --board 9x6 --square 0.025 [--out FILE]``

``--board COLSxROWS`` counts *inner* corners (a board of 10 x 7 squares has 9 x 6). The result is a
calibration file (format in :mod:`companion.io.calibration`) that camera sources read through
``camera.calibration``; the RMS reprojection error is printed (below ~0.5 px is a good calibration).
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.errors import CameraError, CompanionError
from companion.io.calibration import write_calibration
from companion.types import CameraIntrinsics

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
MIN_VIEWS = 3


@dataclass(frozen=True)
class CalibrationResult:
    intrinsics: CameraIntrinsics
    rms_reprojection_px: float
    used: tuple[str, ...]  # images the board was found in
    skipped: tuple[str, ...]  # images without a (complete) board


def parse_board(text: str) -> tuple[int, int]:
    """``"9x6"`` -> (9, 6) inner corners. Raises :class:`CameraError`."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m or int(m.group(1)) < 2 or int(m.group(2)) < 2:
        raise CameraError(f"board must be COLSxROWS inner corners, each >= 2 (e.g. 9x6), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def board_object_points(cols: int, rows: int, square_m: float) -> NDArray[np.float32]:
    """Inner-corner coordinates ``[cols*rows, 3]`` [m] on the board plane z = 0, in OpenCV's order."""
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2)
    pts = np.zeros((cols * rows, 3), np.float32)
    pts[:, :2] = grid * square_m
    return pts


def find_board(grey: NDArray[np.uint8], cols: int, rows: int) -> NDArray[np.float32] | None:
    """Sub-pixel inner corners ``[cols*rows, 1, 2]`` of the board in a grey image, or None."""
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(grey, (cols, rows), flags=flags)
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    return np.asarray(cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1), criteria), dtype=np.float32)


def list_images(folder: str | Path) -> list[Path]:
    d = Path(folder)
    if not d.is_dir():
        raise CameraError(f"image folder {str(d)!r} does not exist or is not a directory")
    paths = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise CameraError(f"image folder {str(d)!r} holds no images ({', '.join(IMAGE_SUFFIXES)})")
    return paths


def calibrate_images(paths: list[Path], cols: int, rows: int, square_m: float) -> CalibrationResult:
    """Calibrate a pinhole + radial-tangential camera from chessboard images.

    Raises :class:`CameraError` for unreadable images, images of different sizes, and when the
    board is found in fewer than 3 images.
    """
    if not square_m > 0:
        raise CameraError(f"square size must be > 0 m, got {square_m}")
    obj = board_object_points(cols, rows, square_m)
    obj_pts, img_pts, used, skipped = [], [], [], []
    size: tuple[int, int] | None = None
    for p in paths:
        raw = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if raw is None:
            raise CameraError(f"cannot read image {p}")
        img = np.asarray(raw, dtype=np.uint8)
        if size is None:
            size = (img.shape[1], img.shape[0])
        elif (img.shape[1], img.shape[0]) != size:
            raise CameraError(f"all images must have one size: {p.name} is {img.shape[1]}x{img.shape[0]}, "
                              f"the first was {size[0]}x{size[1]}")
        corners = find_board(img, cols, rows)
        if corners is None:
            skipped.append(p.name)
            log.info("calibrate: no %dx%d board in %s", cols, rows, p.name)
            continue
        obj_pts.append(obj)
        img_pts.append(corners)
        used.append(p.name)
    if len(used) < MIN_VIEWS:
        raise CameraError(
            f"a {cols}x{rows} chessboard (inner corners) was found in {len(used)} of {len(paths)} images; "
            f"need at least {MIN_VIEWS} (check --board: count inner corners, not squares)"
        )
    assert size is not None
    rms, K, D, _, _ = cv2.calibrateCamera(obj_pts, img_pts, size, None, None)
    d = tuple(float(v) for v in np.ravel(D)[:5])
    intr = CameraIntrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), size[0], size[1], d)
    return CalibrationResult(intr, float(rms), tuple(used), tuple(skipped))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="companion calibrate", description=__doc__.splitlines()[0])
    ap.add_argument("--images", required=True, help="folder of chessboard images")
    ap.add_argument("--board", default="9x6", help="inner corners COLSxROWS (default 9x6)")
    ap.add_argument("--square", type=float, default=0.025, help="square side [m] (default 0.025)")
    ap.add_argument("--out", default=None, help="calibration file to write (default DIR/calibration.yaml)")
    args = ap.parse_args(argv)
    try:
        cols, rows = parse_board(args.board)
        paths = list_images(args.images)
        res = calibrate_images(paths, cols, rows, args.square)
        out = Path(args.out) if args.out else Path(args.images) / "calibration.yaml"
        write_calibration(out, res.intrinsics, res.rms_reprojection_px,
                          board={"cols": cols, "rows": rows, "square_m": args.square}, n_images=len(res.used))
    except CompanionError as e:
        print(f"companion calibrate: error: {e}", file=sys.stderr)
        return 1
    K = res.intrinsics
    print(f"board found in {len(res.used)} of {len(paths)} images"
          + (f" (skipped: {', '.join(res.skipped)})" if res.skipped else ""))
    print(f"image size {K.width}x{K.height}; fx {K.fx:.2f} fy {K.fy:.2f} cx {K.cx:.2f} cy {K.cy:.2f} px; "
          f"distortion {', '.join(f'{v:.4f}' for v in K.distortion)}")
    print(f"RMS reprojection error: {res.rms_reprojection_px:.3f} px")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
