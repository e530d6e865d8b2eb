"""Top-view rendering of the arm with residual and fault indicators (Pillow)."""

from __future__ import annotations

from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

WIDTH, HEIGHT = 640, 480
_ARM_BOX = 480  # left square for the arm, right strip for the indicators


def render_frame(
    info: dict[str, Any], lengths: tuple[float, float, float], width: int = WIDTH, height: int = HEIGHT
) -> np.ndarray:
    """Draw one frame from an env ``info`` dict; returns ``(height, width, 3)`` uint8
    (drawn at 640 x 480 and resampled to another size)."""
    frame = _draw(info, lengths)
    if (width, height) != (WIDTH, HEIGHT):
        frame = np.asarray(Image.fromarray(frame).resize((width, height), Image.Resampling.LANCZOS))
    return frame


class HumanViewer:
    """``render_mode="human"``: a matplotlib window showing the frames in real time (the
    ``plot`` extra). With a non-interactive backend (``MPLBACKEND=Agg``, CI) the frames
    are drawn but nothing is shown."""

    def __init__(self, fps: float, title: str = "ScaraFault") -> None:
        try:
            import matplotlib.pyplot as plt
        except ImportError:
            raise ImportError(
                "render_mode='human' needs matplotlib: pip install 'scara-fault[plot]' (or use 'rgb_array')"
            ) from None
        self._plt = plt
        self.period = 1.0 / fps
        self._fig = plt.figure(title, figsize=(WIDTH / 100, HEIGHT / 100), dpi=100)
        self._ax = self._fig.add_axes((0.0, 0.0, 1.0, 1.0))
        self._ax.set_axis_off()
        self._image: Any = None
        self._last = 0.0

    def show(self, frame: np.ndarray) -> None:
        import time

        if self._image is None:
            self._image = self._ax.imshow(frame)
            self._plt.show(block=False)
        else:
            self._image.set_data(frame)
        self._fig.canvas.draw_idle()
        self._fig.canvas.flush_events()
        wait = self.period - (time.perf_counter() - self._last)
        if wait > 0 and self._plt.get_backend().lower() != "agg":
            time.sleep(wait)  # real time, as MuJoCo's human viewer
        self._last = time.perf_counter()

    def close(self) -> None:
        self._plt.close(self._fig)


def _draw(info: dict[str, Any], lengths: tuple[float, float, float]) -> np.ndarray:
    l1, l2, l3 = lengths
    img = Image.new("RGB", (WIDTH, HEIGHT), (250, 250, 248))
    d = ImageDraw.Draw(img, "RGBA")
    font = ImageFont.load_default()
    reach = l1 + l2
    scale = (_ARM_BOX / 2 - 20) / reach
    cx, cy = _ARM_BOX / 2, HEIGHT / 2

    def to_px(x: float, y: float) -> tuple[float, float]:
        return cx + x * scale, cy - y * scale

    def chain(q: np.ndarray) -> list[tuple[float, float]]:
        e = (l1 * np.cos(q[0]), l1 * np.sin(q[0]))
        t = (e[0] + l2 * np.cos(q[0] + q[1]), e[1] + l2 * np.sin(q[0] + q[1]))
        return [to_px(0.0, 0.0), to_px(*e), to_px(*t)]

    d.ellipse(
        [cx - reach * scale, cy - reach * scale, cx + reach * scale, cy + reach * scale],
        outline=(210, 210, 210),
        width=1,
    )
    q = np.asarray(info["q"])
    q_ref = np.asarray(info["q_ref"])
    d.line(chain(q_ref), fill=(90, 140, 230, 110), width=6, joint="curve")
    pts = chain(q)
    fault_joints = info.get("fault_joints", [False] * 3) if info.get("fault_active") else [False] * 3
    for j, (a, b) in enumerate(zip(pts[:-1], pts[1:], strict=True)):
        color = (210, 50, 40) if fault_joints[j] else (60, 60, 70)
        d.line([a, b], fill=color, width=10)
    for p in pts[:-1]:
        d.ellipse([p[0] - 9, p[1] - 9, p[0] + 9, p[1] + 9], fill=(240, 240, 240), outline=(40, 40, 40), width=2)
    # Tool: radius grows with the stroke q3 (positive downward, toward the viewer's floor).
    tip = pts[-1]
    r = 6 + 14 * float(np.clip(q[2] / l3, 0.0, 1.0))
    tool_color = (210, 50, 40) if fault_joints[2] else (40, 120, 60)
    d.ellipse([tip[0] - r, tip[1] - r, tip[0] + r, tip[1] + r], outline=tool_color, width=3)

    # Indicators: residual bars against thresholds.
    x0 = _ARM_BOX + 10
    d.text((x0, 10), f"t = {info['time']:.2f} s", fill=(0, 0, 0), font=font)
    residual = np.abs(np.asarray(info["residual"]))
    thr = np.asarray(info["threshold"])
    bar_h, top = 280.0, 40.0
    for j in range(3):
        bx = x0 + 10 + j * 45
        full = max(float(thr[j]) * 2.0, 1e-9)
        frac = float(np.clip(residual[j] / full, 0.0, 1.0))
        d.rectangle([bx, top, bx + 25, top + bar_h], outline=(120, 120, 120))
        over = residual[j] > thr[j]
        d.rectangle([bx, top + bar_h * (1 - frac), bx + 25, top + bar_h], fill=(220, 60, 50) if over else (70, 150, 90))
        ty = top + bar_h * 0.5
        d.line([bx - 4, ty, bx + 29, ty], fill=(0, 0, 0), width=2)
        d.text((bx + 4, top + bar_h + 6), f"e{j + 1}", fill=(0, 0, 0), font=font)
    y = top + bar_h + 30
    status = [
        ("FAULT", bool(info.get("fault_active")), (210, 50, 40)),
        ("ALARM", bool(np.isfinite(info.get("alarm_time", np.inf))), (230, 150, 30)),
        ("ENGAGED", bool(info.get("engaged")), (40, 130, 60)),
    ]
    for name, on, color in status:
        d.rectangle([x0, y, x0 + 14, y + 14], fill=color if on else (225, 225, 225), outline=(90, 90, 90))
        d.text((x0 + 22, y + 2), name, fill=(0, 0, 0), font=font)
        y += 24
    return np.asarray(img, dtype=np.uint8)
