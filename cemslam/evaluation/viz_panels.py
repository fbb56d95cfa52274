"""The panels of `cemslam.evaluation.viz.PairView` as PNG files, and the overview figure of all of them.

Every panel is an image of the working resolution (one panel pixel per working pixel): flows and motion fields
in one colour-wheel code (hue = direction, saturation = magnitude up to the optical flow's largest, white = no
motion; a wheel in the corner and the saturation magnitude written on it), photometric errors in one colour map
(inferno, 0 to a common scale written on it; grey where not evaluated), layers as frame I with the other pixels
dimmed. The overview lays the panels out like the paper's Fig. 3 (one column per warp) with a caption.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np

from cemslam.errors import OutputError
from cemslam.evaluation.plots import pyplot
from cemslam.evaluation.viz import FIELDS, WARPS, PairView
from cemslam.io.atomic import write_atomic, write_text_atomic

__all__ = ["OVERVIEW", "PANEL_NAMES", "SUMMARY", "color_wheel", "flow_to_rgb", "make_panels", "write_pair"]

log = logging.getLogger(__name__)

PANEL_NAMES = ("rgb_i", "rgb_j", "difference", "flow", "depth_valid", "seg_static", "seg_dynamic", "seg_carried",
               "seg_left_out",
               *(f"mf_{k}" for k in FIELDS), *(f"error_{k}" for k in WARPS))
"""Every panel file, ``NAME.png``."""
OVERVIEW = "overview.png"
"""The combined figure."""
SUMMARY = "viz.json"
"""The numbers of the pair (`PairView.summary`)."""

_INVALID = np.array([96, 96, 96], np.uint8)
"""Colour of pixels a panel does not evaluate."""


def flow_to_rgb(flow: np.ndarray, max_px: float) -> np.ndarray:
    """Colour-wheel code of a flow: (h, w, 2) pixels -> (h, w, 3) uint8 RGB (hue = direction, saturation =
    ``|flow| / max_px`` clipped to 1, white = zero)."""
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow must be (h, w, 2), got {flow.shape}")
    f = np.nan_to_num(flow.astype(np.float32))
    mag, ang = cv2.cartToPolar(np.ascontiguousarray(f[..., 0]), np.ascontiguousarray(f[..., 1]), angleInDegrees=True)
    hsv = np.empty((*flow.shape[:2], 3), np.uint8)
    hsv[..., 0] = (ang / 2).astype(np.uint8) % 180
    hsv[..., 1] = np.clip(255 * mag / max(max_px, 1e-9), 0, 255).astype(np.uint8)
    hsv[..., 2] = 255
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def color_wheel(size: int) -> np.ndarray:
    """The legend of `flow_to_rgb`: a (size, size, 3) uint8 disk whose pixel at offset ``d`` from the centre has the
    colour of flow ``d`` (rim = the saturation magnitude), grey outside."""
    r = (size - 1) / 2
    v, u = np.mgrid[0:size, 0:size].astype(np.float32)
    d = np.dstack([u - r, v - r]) / max(r, 1e-9)
    wheel = flow_to_rgb(d, 1.0)
    wheel[np.hypot(d[..., 0], d[..., 1]) > 1.0] = _INVALID
    return wheel


def _label(img: np.ndarray, text: str) -> np.ndarray:
    """``img`` with ``text`` in its top-left corner (white on a black outline), scaled to the image width."""
    scale = max(0.3, img.shape[1] / 900)
    org = (3, int(14 * scale / 0.4))
    for colour, thick in (((0, 0, 0), 3), ((255, 255, 255), 1)):
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick, cv2.LINE_AA)
    return img


def _flow_panel(flow: np.ndarray, max_px: float, valid: np.ndarray | None = None) -> np.ndarray:
    img = flow_to_rgb(flow, max_px)
    if valid is not None:
        img[~valid] = _INVALID
    s = max(8, min(img.shape[:2]) // 4)
    img[-s - 2:-2, -s - 2:-2] = color_wheel(s)
    return _label(img, f"rim {max_px:.1f} px")


def _error_panel(err: np.ndarray, vmax: float) -> np.ndarray:
    level = np.clip(np.nan_to_num(err) / vmax * 255, 0, 255).astype(np.uint8)
    img = cv2.cvtColor(cv2.applyColorMap(level, cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)
    img[~np.isfinite(err)] = _INVALID
    return _label(img, f"0-{vmax:.2f}")


def _mask_panel(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    img = rgb.astype(np.float32)
    img[~mask] *= 0.15
    return _label(img.astype(np.uint8), f"{100 * mask.mean():.1f}%")


def error_scale(view: PairView) -> float:
    """The common top of the error colour map: the 99th percentile of every error map and the frame difference."""
    values = np.concatenate([e[np.isfinite(e)] for e in (view.difference, *view.errors.values())])
    return max(float(np.percentile(values, 99)), 1e-3) if values.size else 1.0


def make_panels(view: PairView) -> dict[str, np.ndarray]:
    """Every panel of `PANEL_NAMES`: name -> (h, w, 3) uint8 RGB at working resolution."""
    vmax = error_scale(view)
    m = max(view.max_flow_px, 1e-3)
    panels = {"rgb_i": view.rgb_i.copy(), "rgb_j": view.rgb_j.copy(),
              "difference": _error_panel(view.difference, vmax), "flow": _flow_panel(view.flow, m),
              "depth_valid": _mask_panel(view.rgb_i, view.valid), "seg_static": _mask_panel(view.rgb_i, view.static),
              "seg_dynamic": _mask_panel(view.rgb_i, view.dynamic),
              "seg_carried": _mask_panel(view.rgb_i, view.carried if view.carried is not None
                                         else np.zeros_like(view.dynamic)),
              "seg_left_out": _mask_panel(view.rgb_i, view.left_out if view.left_out is not None
                                          else np.zeros_like(view.dynamic))}
    panels.update({f"mf_{k}": _flow_panel(view.fields[k], m, view.valid) for k in FIELDS})
    panels.update({f"error_{k}": _error_panel(view.errors[k], vmax) for k in WARPS})
    return {k: panels[k] for k in PANEL_NAMES}


_LAYOUT = (
    ("rgb_i", "(a) $I_I$"), ("flow", "(d) optical flow"), ("depth_valid", "(g) depth of $I_I$ (global weights)"),
    ("seg_static", "(j) $Seg_{static}$"), ("seg_dynamic", "(m) $Seg_{dynamic}$"),
    ("rgb_j", "(b) $I_J$"), ("error_flow", "(e) $|I_I - I_J^{W_{flow}}|$"), ("mf_global", "(h) $MF_{global}$"),
    ("mf_static", "(k) $MF_{static}$"), ("mf_dynamic", "(n) $MF_{dynamic}$"),
    ("difference", "(c) $|I_I - I_J|$"), (None, "(f) flow colour code"), ("error_global", "(i) $|I_I - I_J^{W_{global}}|$"),
    ("error_static", "(l) $|I_I - I_J^{W_{static}}|$"), ("error_dynamic", "(o) $|I_I - I_J^{W_{dynamic}}|$"),
    ("", ""), ("", ""), ("", ""), ("seg_carried", "(p) mask carried from $I_{I-1}$"),
    ("seg_left_out", "(q) left out of the estimate"),
)
"""The overview's panels, row by row (5 columns: inputs, flow, global, static, dynamic; the last row: the moving-object
evidence beside Net_SEG's split above it); None: the colour wheel; "": an empty cell."""


def _caption(view: PairView, vmax: float) -> str:
    means = view.mean_errors
    rows = [f"mean photometric error over {region} pixels: " + ", ".join(
        f"{k} {means[region][k]:.4f}" for k in WARPS) for region in ("all", "static", "dynamic")]
    twists = {**view.twists, "front end": view.frontend_twist}
    motion = "Motions |tau| mm / |omega| deg: " + ", ".join(
        f"{k} {1000 * np.linalg.norm(t[:3]):.1f} / {np.degrees(np.linalg.norm(t[3:])):.2f}" if t is not None
        else f"{k} failed ({view.frontend_reason})" for k, t in twists.items())
    return "\n".join([
        f"Layers: {view.layers}. Global: one rigid fit to every pixel with depth.", motion + " (front end: its own "
        "estimate, IRLS and refinement" + ("; refitted on the deeper samples, behind the movers" if
                                           view.frontend_background_fit else "") + ").",
        f"Flow and motion fields: hue = direction, saturation up to {view.max_flow_px:.2f} px (the largest optical "
        f"flow), grey = no depth. Errors: |RGB| in [0, 1], mean of the channels, colour scale 0-{vmax:.2f}.",
        _evidence(view), *rows])


def _evidence(view: PairView) -> str:
    """The caption's line on the moving-object evidence: what was proposed, carried, gated and left out."""
    summary = view.summary()
    line = (f"Moving objects: Net_SEG's dynamic layer {100 * summary['dynamic_fraction']:.1f}%, carried from I-1 "
            f"{100 * summary['carried_fraction']:.1f}%, left out of the estimate {100 * summary['left_out_fraction']:.1f}%")
    if np.isfinite(view.frontend_shift_sigma):
        line += f"; leaving the gated mask out moves the estimate {view.frontend_shift_sigma:.2f} sd"
        if np.isfinite(view.frontend_motion_gain):
            line += f", photometric misfit camera / own motion {view.frontend_motion_gain:.2f}"
        line += " (dropped)" if view.frontend_mask_dropped else " (it stands)"
    return line + "."


def _write_overview(view: PairView, panels: dict[str, np.ndarray], path: Path) -> None:
    plt = pyplot()
    h, w = view.flow.shape[:2]
    cols = 5
    rows = len(_LAYOUT) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(cols * 3.0, rows * 3.0 * h / w + 1.8))
    for ax, (name, title) in zip(axes.ravel(), _LAYOUT, strict=True):
        ax.axis("off")
        if name == "":
            continue
        ax.imshow(color_wheel(min(h, w)) if name is None else panels[name])
        ax.set_title(title, fontsize=9)
    vmax = error_scale(view)
    fig.suptitle(f"frames {view.frames[0]} -> {view.frames[1]}, front end {view.frontend}", fontsize=11)
    fig.text(0.01, 0.01, _caption(view, vmax), fontsize=7.5, va="bottom", ha="left", family="monospace")
    fig.subplots_adjust(left=0.01, right=0.99, top=0.93, bottom=0.18, wspace=0.04, hspace=0.18)
    try:
        write_atomic(path, lambda tmp: fig.savefig(tmp, format="png", dpi=100))
    finally:
        plt.close(fig)


def write_pair(view: PairView, out_dir: Path | str) -> list[Path]:
    """Write every panel (``NAME.png`` of `PANEL_NAMES`), `OVERVIEW` and `SUMMARY` into ``out_dir``.

    Returns:
        The files written, panels first.

    Raises:
        OutputError: ``out_dir`` cannot be created or written.
    """
    out = Path(out_dir)
    panels = make_panels(view)
    files = []
    try:
        out.mkdir(parents=True, exist_ok=True)
        for name, img in panels.items():
            ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            if not ok:
                raise OSError(f"cannot encode panel {name}")
            files.append(write_atomic(out / f"{name}.png", lambda tmp, data=png: tmp.write_bytes(data.tobytes())))
        _write_overview(view, panels, out / OVERVIEW)
        files.append(out / OVERVIEW)
        files.append(write_text_atomic(out / SUMMARY, json.dumps(view.summary(), indent=2) + "\n"))
    except OSError as e:
        raise OutputError(f"{out}: cannot write the viz files ({e.strerror or e})") from None
    log.info("wrote %d viz files to %s", len(files), out)
    return files
