"""Pictures people would rather look at than read: depth, confidence, uncertainty, error and
plane-flow maps as 8-bit RGB arrays (numpy + OpenCV), and a PNG writer.

Every function takes ``[H, W]`` (or ``[H, W, 2]`` for flow) numpy arrays and returns
``uint8 [H, W, 3]`` RGB; invalid pixels are black.
"""

from __future__ import annotations

import pathlib

import cv2
import numpy as np


def colorize(values: np.ndarray, lo: float, hi: float, *, valid: np.ndarray | None = None,
             colormap: int = cv2.COLORMAP_TURBO) -> np.ndarray:
    """Map ``values`` linearly from ``[lo, hi]`` onto an OpenCV colour map (clipped).

    Returns ``uint8 [H, W, 3]`` RGB; pixels where ``valid`` is False (or not finite) are black.
    """
    values = np.asarray(values, np.float64)
    ok = np.isfinite(values) if valid is None else (np.asarray(valid, bool) & np.isfinite(values))
    scale = hi - lo if hi > lo else 1.0
    unit = np.clip((np.where(ok, values, lo) - lo) / scale, 0.0, 1.0)
    bgr = cv2.applyColorMap(np.rint(unit * 255).astype(np.uint8), colormap)
    rgb = bgr[..., ::-1].copy()
    rgb[~ok] = 0
    return rgb


def colorize_depth(depth: np.ndarray, depth_min: float, depth_max: float, *, valid=None) -> np.ndarray:
    """Depth in inverse-depth space (near = red end of TURBO, far = blue end); 0 depth is invalid."""
    depth = np.asarray(depth, np.float64)
    ok = depth > 0 if valid is None else (np.asarray(valid, bool) & (depth > 0))
    inv = np.where(ok, 1.0 / np.where(ok, depth, 1.0), 0.0)
    return colorize(inv, 1.0 / depth_max, 1.0 / depth_min, valid=ok)


def colorize_confidence(confidence: np.ndarray) -> np.ndarray:
    """Confidence in ``[0, 1]`` (dark = low, bright = high) on the ``inferno`` map."""
    return colorize(confidence, 0.0, 1.0, colormap=cv2.COLORMAP_INFERNO)


def colorize_uncertainty(sigma: np.ndarray, hi: float | None = None) -> np.ndarray:
    """Uncertainty (e.g. E[sigma2] in z units) from 0 to ``hi`` (default: its 99th percentile)."""
    sigma = np.asarray(sigma, np.float64)
    finite = sigma[np.isfinite(sigma)]
    hi = float(np.percentile(finite, 99)) if hi is None and finite.size else (hi or 1.0)
    return colorize(sigma, 0.0, hi, colormap=cv2.COLORMAP_VIRIDIS)


def colorize_error(error: np.ndarray, max_error: float, *, valid=None) -> np.ndarray:
    """Absolute error from 0 (dark) to ``max_error`` (bright) on ``hot``; invalid is black."""
    return colorize(np.abs(error), 0.0, max_error, valid=valid, colormap=cv2.COLORMAP_HOT)


def flow_to_color(flow: np.ndarray, max_norm: float | None = None) -> np.ndarray:
    """An optical-flow colour wheel picture of a ``[H, W, 2]`` ``(dx, dy)`` field.

    Hue is the direction (``+x`` red, ``+y`` -- down in the image -- yellow-green, ``-x`` cyan,
    ``-y`` violet), saturation the magnitude relative to ``max_norm`` (default: the largest
    magnitude), value 1: zero flow is white, as in the usual flow visualisations.
    """
    flow = np.asarray(flow, np.float64)
    dx, dy = flow[..., 0], flow[..., 1]
    mag = np.hypot(dx, dy)
    max_norm = float(mag.max()) if max_norm is None else float(max_norm)
    angle = np.mod(np.arctan2(dy, dx), 2 * np.pi)
    hsv = np.zeros(flow.shape[:2] + (3,), np.float32)
    hsv[..., 0] = np.rad2deg(angle)  # OpenCV float HSV: hue in degrees [0, 360)
    hsv[..., 1] = np.clip(mag / max_norm, 0.0, 1.0) if max_norm > 0 else 0.0
    hsv[..., 2] = 1.0
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return np.rint(np.clip(rgb, 0, 1) * 255).astype(np.uint8)


def save_png(path: str | pathlib.Path, rgb: np.ndarray) -> None:
    """Write a ``uint8 [H, W, 3]`` RGB (or ``[H, W]`` grey) array as PNG, creating folders."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rgb = np.asarray(rgb)
    img = rgb[..., ::-1] if rgb.ndim == 3 else rgb
    try:
        ok = cv2.imwrite(str(path), np.ascontiguousarray(img))
    except cv2.error as exc:
        raise ValueError(f"{path}: could not write the PNG ({exc.msg.strip()})") from None
    if not ok:
        raise ValueError(f"{path}: could not write the PNG")


def reliability_diagram(table: dict, size: int = 320) -> np.ndarray:
    """A reliability diagram of :func:`ds_pmnet_jax.metrics.reliability`'s table as an RGB
    ``[size, size, 3]`` uint8 picture: one bar per bin up to its observed frequency (blue), its
    mean predicted probability as a tick (orange), and the diagonal of perfect calibration."""
    import cv2

    margin = size // 10
    inner = size - 2 * margin
    img = np.full((size, size, 3), 255, np.uint8)

    def xy(px: float, py: float) -> tuple[int, int]:
        return int(round(margin + px * inner)), int(round(size - margin - py * inner))

    cv2.rectangle(img, xy(0, 0), xy(1, 1), (0, 0, 0), 1)
    for b in table["bins"]:
        if not b["count"]:
            continue
        cv2.rectangle(img, xy(b["lo"] + 0.01, 0), xy(b["hi"] - 0.01, b["frequency"]), (70, 110, 200), -1)
        cv2.line(img, xy(b["lo"] + 0.01, b["mean_prob"]), xy(b["hi"] - 0.01, b["mean_prob"]), (240, 140, 20), 2)
    cv2.line(img, xy(0, 0), xy(1, 1), (120, 120, 120), 1, cv2.LINE_AA)
    cv2.putText(img, f"ECE {table['ece']:.3f}", (margin + 4, margin + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "predicted P(|z - mu| < R2)", (margin, size - margin // 3), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "observed", (2, margin - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    return img

