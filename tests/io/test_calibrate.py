"""`companion calibrate` on chessboard images synthesised through a known camera."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.geometry import R_from_euler
from companion.io.calibrate import main, parse_board
from companion.io.calibration import load_calibration
from companion.errors import CameraError

W, H = 640, 480
FX, FY, CX, CY = 520.0, 515.0, 318.0, 243.0
COLS, ROWS, SQUARE_M = 9, 6, 0.025


def _board_texture(square_px: int = 40, margin_px: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """A (COLS+1) x (ROWS+1)-square chessboard image and the matrix texture px -> board metres."""
    nx, ny = COLS + 1, ROWS + 1
    tex = np.full((ny * square_px + 2 * margin_px, nx * square_px + 2 * margin_px), 255, np.uint8)
    for j in range(ny):
        for i in range(nx):
            if (i + j) % 2 == 0:
                y0, x0 = margin_px + j * square_px, margin_px + i * square_px
                tex[y0 : y0 + square_px, x0 : x0 + square_px] = 0
    s = SQUARE_M / square_px
    o = margin_px + square_px  # texture px of the first inner corner
    A = np.array([[s, 0, -o * s], [0, s, -o * s], [0, 0, 1.0]])
    return tex, A


def _synthesise(folder: Path, n_views: int = 14, seed: int = 0) -> None:
    """Project the board through K with varied poses: image = K [r1 r2 t] A texture (a homography)."""
    folder.mkdir(exist_ok=True)
    rng = np.random.default_rng(seed)
    tex, A = _board_texture()
    K = np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1.0]])
    centre = np.array([(COLS - 1) * SQUARE_M / 2, (ROWS - 1) * SQUARE_M / 2, 0.0])
    for k in range(n_views):
        R = R_from_euler(rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3))
        t = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1), rng.uniform(0.35, 0.6)]) - R @ centre
        Hm = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ A
        img = cv2.warpPerspective(tex, Hm, (W, H), flags=cv2.INTER_LINEAR, borderValue=180)
        img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(folder / f"view_{k:02d}.png"), img)


def test_recovers_known_intrinsics(tmp_path: Path, capsys) -> None:
    _synthesise(tmp_path / "imgs")
    out = tmp_path / "cam.yaml"
    assert main(["--images", str(tmp_path / "imgs"), "--board", "9x6", "--square", "0.025", "--out", str(out)]) == 0
    K = load_calibration(out)
    assert (K.width, K.height) == (W, H)
    assert K.fx == pytest.approx(FX, rel=0.01) and K.fy == pytest.approx(FY, rel=0.01)
    assert abs(K.cx - CX) < 4.0 and abs(K.cy - CY) < 4.0
    # no distortion was put in: the fitted model must move pixels by well under a pixel where boards were
    u, v = np.meshgrid(np.linspace(0.2 * W, 0.8 * W, 9), np.linspace(0.2 * H, 0.8 * H, 9))
    uv = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(uv, K.K, np.array(K.distortion), P=K.K).reshape(-1, 2)
    assert np.max(np.linalg.norm(und - uv.reshape(-1, 2), axis=1)) < 0.5
    text = capsys.readouterr().out
    assert "RMS reprojection error:" in text
    rms = float(text.split("RMS reprojection error:")[1].split()[0])
    assert rms < 0.5


def test_empty_folder_and_missing_board_give_clear_errors(tmp_path: Path, capsys) -> None:
    (tmp_path / "empty").mkdir()
    assert main(["--images", str(tmp_path / "empty")]) == 1
    assert "holds no images" in capsys.readouterr().err
    noise = tmp_path / "noise"
    noise.mkdir()
    rng = np.random.default_rng(1)
    for k in range(3):
        cv2.imwrite(str(noise / f"{k}.png"), rng.integers(0, 256, (120, 160), dtype=np.uint8))
    assert main(["--images", str(noise)]) == 1
    err = capsys.readouterr().err
    assert "9x6 chessboard (inner corners) was found in 0 of 3 images" in err
    assert not (noise / "calibration.yaml").exists()


def test_board_argument() -> None:
    assert parse_board("9x6") == (9, 6) and parse_board(" 7X5 ") == (7, 5)
    with pytest.raises(CameraError, match="COLSxROWS"):
        parse_board("9by6")
    with pytest.raises(CameraError, match="COLSxROWS"):
        parse_board("1x6")
