"""Drawing 3D boxes into views (OpenCV only; host-side numpy).

Boxes are `(cx, cy, cz, dx, dy, dz)` centre + size in world metres, optionally with a 7th yaw column (radians about
+z). Cameras follow `nerfdet_jax.geometry`: world2cam [4, 4] (OpenCV axes), intrinsics [3, 3] at the image
resolution, pixel centres at integer (u, v).

Edges are clipped against the near plane in camera space before projection (a segment crossing z = 0 projects
to a line through infinity, so clipping after projection would draw the wrong part), then to the image.
"""

from collections.abc import Sequence

import cv2
import numpy as np

# A fixed palette (RGB) indexed by class label; tab10 then tab10 light.
PALETTE = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
    (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207), (174, 199, 232), (255, 187, 120),
    (152, 223, 138), (255, 152, 150), (197, 176, 213), (196, 156, 148), (247, 182, 210), (199, 199, 199),
    (219, 219, 141), (158, 218, 229))

# Corner c has offsets (+-dx/2, +-dy/2, +-dz/2) with bit 2 -> x, bit 1 -> y, bit 0 -> z (1 = plus); an edge joins
# corners that differ in one bit.
BOX_EDGES = tuple((a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count('1') == 1)


def box_corners(boxes: np.ndarray) -> np.ndarray:
  """Corners of boxes. boxes: [K, 6] (or [K, 7] with yaw) world metres -> [K, 8, 3], order as BOX_EDGES."""
  boxes = np.asarray(boxes, np.float64).reshape(-1, np.shape(boxes)[-1])
  bits = np.array([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)], np.float64) - 0.5
  offsets = bits[None] * boxes[:, None, 3:6]
  if boxes.shape[-1] > 6:
    cos, sin = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    x, y = offsets[..., 0].copy(), offsets[..., 1].copy()
    offsets[..., 0], offsets[..., 1] = cos * x - sin * y, sin * x + cos * y
  return boxes[:, None, :3] + offsets


def _clip_to_rect(p0: np.ndarray, p1: np.ndarray, u_max: float, v_max: float):
  """Liang-Barsky clip of segment p0 -> p1 to [0, u_max] x [0, v_max]; None when nothing is left."""
  delta = p1 - p0
  t0, t1 = 0.0, 1.0
  for p, q in ((-delta[0], p0[0]), (delta[0], u_max - p0[0]), (-delta[1], p0[1]), (delta[1], v_max - p0[1])):
    if p == 0:
      if q < 0:
        return None
      continue
    t = q / p
    if p < 0:
      t0 = max(t0, t)
    else:
      t1 = min(t1, t)
    if t0 > t1:
      return None
  return p0 + t0 * delta, p0 + t1 * delta


def project_box_edges(box: np.ndarray, world2cam: np.ndarray, intrinsics: np.ndarray, image_hw: Sequence[int],
                      near: float = 0.05) -> list[tuple[tuple[float, float], tuple[float, float]]]:
  """The visible parts of a box's 12 edges in pixel coordinates.

  Args:
    box: [6] (or [7] with yaw) world metres.
    world2cam: [4, 4]; intrinsics: [3, 3] at image_hw; image_hw: (H, W).
    near: camera-z (metres) of the clipping plane.

  Returns:
    A list of ((u0, v0), (u1, v1)) float segments inside [0, W - 1] x [0, H - 1]; edges wholly behind the near
    plane or outside the image are left out.
  """
  corners = box_corners(np.asarray(box)[None])[0]
  world2cam = np.asarray(world2cam, np.float64)
  intrinsics = np.asarray(intrinsics, np.float64)
  cam = corners @ world2cam[:3, :3].T + world2cam[:3, 3]
  height, width = image_hw
  segments = []
  for a, b in BOX_EDGES:
    start, end = cam[a], cam[b]
    if start[2] < near and end[2] < near:
      continue
    if start[2] < near:
      start = start + (end - start) * (near - start[2]) / (end[2] - start[2])
    elif end[2] < near:
      end = end + (start - end) * (near - end[2]) / (start[2] - end[2])
    pix = np.stack([start, end]) @ intrinsics.T
    uv = pix[:, :2] / pix[:, 2:]
    clipped = _clip_to_rect(uv[0], uv[1], width - 1, height - 1)
    if clipped is not None:
      segments.append((tuple(float(v) for v in clipped[0]), tuple(float(v) for v in clipped[1])))
  return segments


def draw_boxes(image_rgb: np.ndarray, boxes: np.ndarray, labels: np.ndarray, world2cam: np.ndarray,
               intrinsics: np.ndarray, class_names: Sequence[str] | None = None,
               scores: np.ndarray | None = None, colors: Sequence[Sequence[int]] | None = None,
               thickness: int = 1) -> np.ndarray:
  """Draws boxes into a copy of an image.

  Args:
    image_rgb: [H, W, 3] uint8 RGB.
    boxes: [K, 6] (or [K, 7]) world metres; labels: [K] class indices (colour, and name with class_names).
    world2cam: [4, 4]; intrinsics: [3, 3] at the image resolution.
    class_names: names by label; when given (or with scores) a text label is written at the box's top.
    scores: [K] optional detection scores, written after the name.
    colors: RGB per class label (default PALETTE, cycled).
    thickness: line width in pixels.

  Returns:
    A new [H, W, 3] uint8 image.
  """
  out = np.ascontiguousarray(np.array(image_rgb, np.uint8, copy=True))
  palette = PALETTE if colors is None else colors
  height, width = out.shape[:2]
  boxes = np.asarray(boxes).reshape(-1, np.shape(boxes)[-1] if np.size(boxes) else 6)
  for k, box in enumerate(boxes):
    label = int(labels[k])
    color = tuple(int(c) for c in palette[label % len(palette)])
    segments = project_box_edges(box, world2cam, intrinsics, (height, width))
    for (u0, v0), (u1, v1) in segments:
      cv2.line(out, (int(round(u0)), int(round(v0))), (int(round(u1)), int(round(v1))), color, thickness,
               cv2.LINE_8)
    if segments and (class_names is not None or scores is not None):
      text = class_names[label] if class_names is not None else str(label)
      if scores is not None:
        text += f' {float(scores[k]):.2f}'
      points = np.array([p for segment in segments for p in segment])
      top = points[points[:, 1].argmin()]
      origin = (int(np.clip(top[0], 0, max(width - 20, 0))), int(np.clip(top[1] - 2, 8, height - 1)))
      cv2.putText(out, text, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.35, color, 1, cv2.LINE_AA)
  return out
