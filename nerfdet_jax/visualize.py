"""Drawing 3D boxes into views (OpenCV only; host-side numpy).

Boxes are `(cx, cy, cz, dx, dy, dz)` centre + size in world metres, optionally with a 7th yaw column (radians about
+z). Cameras follow `nerfdet_jax.geometry`: world2cam [4, 4] (OpenCV axes), intrinsics [3, 3] at the image
resolution, pixel centres at integer (u, v).

Edges are clipped against the near plane in camera space before projection (a segment crossing z = 0 projects
to a line through infinity, so clipping after projection would draw the wrong part), then to the image.
"""

import dataclasses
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


# ----------------------------------------------------------------------------------------------- detections

WHITE = (255, 255, 255)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def upscale_view(image_rgb: np.ndarray, intrinsics: np.ndarray, min_width: int = 320
                 ) -> tuple[np.ndarray, np.ndarray]:
  """Nearest-neighbour upscale by the smallest integer factor f that makes the image >= min_width wide (legible
  boxes and text on small images), with the intrinsics that go with it: pixel centre u maps to f u + (f - 1) / 2.

  image_rgb: [H, W, 3]; intrinsics: [3, 3] at (H, W). Returns ([f H, f W, 3], [3, 3]).
  """
  factor = max(1, -(-int(min_width) // image_rgb.shape[1]))
  intrinsics = np.asarray(intrinsics, np.float64)
  if factor == 1:
    return np.asarray(image_rgb), intrinsics
  image = cv2.resize(np.ascontiguousarray(image_rgb), None, fx=factor, fy=factor, interpolation=cv2.INTER_NEAREST)
  affine = np.array([[factor, 0, (factor - 1) / 2], [0, factor, (factor - 1) / 2], [0, 0, 1]])
  return image, affine @ intrinsics


def draw_detections(image_rgb: np.ndarray, world2cam: np.ndarray, intrinsics: np.ndarray,
                    pred_boxes: np.ndarray, pred_labels: np.ndarray, pred_scores: np.ndarray | None = None,
                    gt_boxes: np.ndarray | None = None, class_names: Sequence[str] | None = None) -> np.ndarray:
  """One view with predicted boxes (class colour, 2 px, name and score) and ground truth (white, 1 px, on top).

  Args:
    image_rgb: [H, W, 3] uint8; world2cam: [4, 4]; intrinsics: [3, 3] at (H, W).
    pred_boxes: [P, 6] (or 7) world metres; pred_labels: [P]; pred_scores: [P] or None.
    gt_boxes: [G, 6] (or 7) or None.
    class_names: names by label for the text.

  Returns:
    A new [H, W, 3] uint8 image.
  """
  out = draw_boxes(image_rgb, pred_boxes, pred_labels, world2cam, intrinsics, class_names=class_names,
                   scores=pred_scores, thickness=2)
  if gt_boxes is not None and len(gt_boxes):
    out = draw_boxes(out, gt_boxes, np.zeros(len(gt_boxes), int), world2cam, intrinsics, colors=[WHITE])
  return out


# ----------------------------------------------------------------------------------------------- top view

@dataclasses.dataclass(frozen=True)
class TopViewFrame:
  """How world (x, y) metres map to pixels of a top view: u = (x - x_min) ppm, v = (y_max - y) ppm (y up)."""
  x_min: float
  y_max: float
  pixels_per_metre: float

  def to_pixel(self, xy: np.ndarray) -> np.ndarray:
    """[..., 2] world (x, y) metres -> [..., 2] continuous (u, v) pixels (pixel centres at integers)."""
    xy = np.asarray(xy, np.float64)
    return np.stack([(xy[..., 0] - self.x_min), (self.y_max - xy[..., 1])], axis=-1) * self.pixels_per_metre


def _footprint(box: np.ndarray) -> np.ndarray:
  """[4, 2] world (x, y) of a box's bottom face, in drawing order (corners 0, 2, 6, 4 of box_corners)."""
  return box_corners(np.asarray(box)[None])[0][[0, 2, 6, 4], :2]


def _poly(image, frame: TopViewFrame, xy, color, thickness) -> None:
  pts = np.round(frame.to_pixel(xy)).astype(np.int32)
  cv2.polylines(image, [pts], True, color, thickness, cv2.LINE_8)


def _dashed_rect(image, frame: TopViewFrame, lo, hi, color, dash: int = 8) -> None:
  corners = frame.to_pixel(np.array([[lo[0], lo[1]], [lo[0], hi[1]], [hi[0], hi[1]], [hi[0], lo[1]]]))
  for a, b in zip(corners, np.roll(corners, -1, axis=0)):
    length = float(np.linalg.norm(b - a))
    for start in np.arange(0.0, length, 2 * dash):
      p = a + (b - a) * start / max(length, 1e-9)
      q = a + (b - a) * min(start + dash, length) / max(length, 1e-9)
      cv2.line(image, tuple(int(round(v)) for v in p), tuple(int(round(v)) for v in q), color, 1)


def _nice_step(span: float, target_ticks: int = 5) -> float:
  """A round tick / bar length (1, 2, 2.5 or 5 times a power of ten) giving about target_ticks over span."""
  raw = max(span, 1e-6) / target_ticks
  power = 10.0 ** np.floor(np.log10(raw))
  return float(next(m * power for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * power >= raw))


def bird_eye_view(cam2world: np.ndarray, grid_lo: Sequence[float], grid_hi: Sequence[float],
                  pred_boxes: np.ndarray, pred_labels: np.ndarray, pred_scores: np.ndarray | None,
                  gt_boxes: np.ndarray | None = None, class_names: Sequence[str] | None = None,
                  target_cam2world: np.ndarray | None = None, points: np.ndarray | None = None,
                  point_colors: np.ndarray | None = None, size: int = 640, title: str = ''
                  ) -> tuple[np.ndarray, TopViewFrame]:
  """A top-down picture of a scene: the voxel grid's extent (dashed), cameras (dot + viewing direction; source
  views yellow, held-out targets magenta), optional points (their colours, slightly dimmed), ground truth
  (white, 1 px) and predictions (class colour, 2 px, with name and score), a scale bar of a round length. World
  x to the right, y up.

  Args:
    cam2world: [V, 4, 4] source cameras; target_cam2world: [Vt, 4, 4] or None.
    grid_lo, grid_hi: (x, y, z) world metres of the grid's extent.
    pred_boxes: [P, 6] (or 7); pred_labels: [P]; pred_scores: [P] or None; gt_boxes: [G, 6] (or 7) or None.
    class_names: names by label.
    points: [N, 3] world metres (e.g. back-projected depth) and point_colors [N, 3] uint8 RGB, or None.
    size: pixels of the longer side (about).
    title: written at the top left.

  Returns:
    ([h, w, 3] uint8 RGB image, the TopViewFrame that maps world (x, y) to its pixels).
  """
  cam2world = np.asarray(cam2world, np.float64).reshape(-1, 4, 4)
  targets = np.zeros((0, 4, 4)) if target_cam2world is None else np.asarray(target_cam2world).reshape(-1, 4, 4)
  pred_boxes = np.asarray(pred_boxes, np.float64).reshape(-1, np.shape(pred_boxes)[-1] if np.size(pred_boxes) else 6)
  gt = np.zeros((0, 6)) if gt_boxes is None else np.asarray(gt_boxes, np.float64).reshape(
      -1, np.shape(gt_boxes)[-1] if np.size(gt_boxes) else 6)
  extent = [np.array([grid_lo[:2], grid_hi[:2]], np.float64), cam2world[:, :2, 3], targets[:, :2, 3]]
  for boxes in (pred_boxes, gt):
    if len(boxes):
      extent.append(box_corners(boxes)[..., :2].reshape(-1, 2))
  if points is not None and len(points):
    extent.append(np.percentile(np.asarray(points)[:, :2], [2, 98], axis=0))
  extent = np.concatenate(extent)
  margin = 0.4
  lo, hi = extent.min(0) - margin, extent.max(0) + margin
  ppm = float(size) / float(max(hi - lo))
  width, height = int(np.ceil((hi[0] - lo[0]) * ppm)) + 1, int(np.ceil((hi[1] - lo[1]) * ppm)) + 1
  frame = TopViewFrame(x_min=float(lo[0]), y_max=float(hi[1]), pixels_per_metre=ppm)
  image = np.full((height, width, 3), 24, np.uint8)

  if points is not None and len(points):
    uv = np.round(frame.to_pixel(np.asarray(points)[:, :2])).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    colors = (np.full((len(uv), 3), 160) if point_colors is None else np.asarray(point_colors)).astype(np.float64)
    image[uv[inside, 1], uv[inside, 0]] = (0.85 * colors[inside] + 0.15 * 24).astype(np.uint8)
  _dashed_rect(image, frame, grid_lo, grid_hi, (110, 110, 110))
  for poses, color in ((cam2world, (250, 210, 40)), (targets, (230, 60, 230))):
    for pose in poses:
      centre = frame.to_pixel(pose[:2, 3])
      forward = pose[:2, 2] / max(float(np.linalg.norm(pose[:2, 2])), 1e-6)
      tip = frame.to_pixel(pose[:2, 3] + 0.3 * forward)
      cv2.line(image, tuple(np.round(centre).astype(int)), tuple(np.round(tip).astype(int)), color, 1, cv2.LINE_AA)
      cv2.circle(image, tuple(np.round(centre).astype(int)), 3, color, -1, cv2.LINE_AA)
  for k, box in enumerate(pred_boxes):
    color = tuple(int(c) for c in PALETTE[int(pred_labels[k]) % len(PALETTE)])
    _poly(image, frame, _footprint(box), color, 2)
    text = class_names[int(pred_labels[k])] if class_names is not None else str(int(pred_labels[k]))
    if pred_scores is not None:
      text += f' {float(pred_scores[k]):.2f}'
    anchor = frame.to_pixel(_footprint(box)).min(0)
    cv2.putText(image, text, (int(anchor[0]), max(int(anchor[1]) - 3, 10)), _FONT, 0.35, color, 1, cv2.LINE_AA)
  for box in gt:
    _poly(image, frame, _footprint(box), WHITE, 1)

  bar = _nice_step(0.25 * (hi[0] - lo[0]), 1)
  x0, y0 = 10, height - 12
  cv2.line(image, (x0, y0), (x0 + int(round(bar * ppm)), y0), WHITE, 2)
  cv2.putText(image, f'{bar:g} m', (x0, y0 - 5), _FONT, 0.4, WHITE, 1, cv2.LINE_AA)
  legend = 'white: ground truth  colour: predictions  yellow: source cameras  magenta: targets  dashed: grid'
  cv2.putText(image, title, (8, 16), _FONT, 0.45, WHITE, 1, cv2.LINE_AA)
  cv2.putText(image, legend, (8, 32), _FONT, 0.33, (200, 200, 200), 1, cv2.LINE_AA)
  return image, frame


# ----------------------------------------------------------------------------------------------- PLY export

def write_boxes_ply(path: str, pred_boxes: np.ndarray, pred_labels: np.ndarray,
                    pred_scores: np.ndarray | None = None, gt_boxes: np.ndarray | None = None,
                    class_names: Sequence[str] | None = None, points: np.ndarray | None = None,
                    point_colors: np.ndarray | None = None) -> dict[str, int]:
  """Writes boxes as coloured wireframes (and optional coloured points) into an ASCII PLY file.

  Vertices: 8 corners per predicted box (in the order given, corner order of box_corners), then 8 per ground-truth
  box, then the points; edges (vertex1, vertex2, colour): the 12 edges of every box. Predictions take their class
  colour, ground truth is white. A header comment per box names its kind, label and score. MeshLab shows the
  vertices and edges; Open3D reads the wireframes with `o3d.io.read_line_set(path)` and the points with
  `o3d.io.read_point_cloud(path)`.

  Args:
    path: the .ply file to write (its folder must exist).
    pred_boxes: [P, 6] (or 7) world metres; pred_labels: [P]; pred_scores: [P] or None.
    gt_boxes: [G, 6] (or 7) or None.
    class_names: names by label, for the comments.
    points: [N, 3] world metres; point_colors: [N, 3] uint8 RGB (grey if None).

  Returns:
    Counts {'predictions': P, 'ground_truth': G, 'points': N, 'vertices': ..., 'edges': ...}.
  """
  def as_boxes(boxes):
    if boxes is None or not np.size(boxes):
      return np.zeros((0, 6))
    boxes = np.asarray(boxes, np.float64)
    return boxes.reshape(-1, boxes.shape[-1])

  pred, gt = as_boxes(pred_boxes), as_boxes(gt_boxes)
  points = np.zeros((0, 3)) if points is None else np.asarray(points, np.float64).reshape(-1, 3)
  if point_colors is None:
    point_colors = np.full((len(points), 3), 180)
  point_colors = np.asarray(point_colors).reshape(-1, 3).astype(np.uint8)
  name = lambda label: class_names[int(label)] if class_names is not None else str(int(label))
  comments = [f'nerfdet_jax boxes: {len(pred)} predictions, then {len(gt)} ground truth, 8 corners each; '
              f'then {len(points)} points']
  colors = []
  for k in range(len(pred)):
    score = '' if pred_scores is None else f' score {float(pred_scores[k]):.5f}'
    comments.append(f'prediction {k} label {int(pred_labels[k])} class {name(pred_labels[k])}{score}')
    colors.append(PALETTE[int(pred_labels[k]) % len(PALETTE)])
  for k in range(len(gt)):
    comments.append(f'ground_truth {k}')
    colors.append(WHITE)
  corners = np.concatenate([box_corners(b).reshape(-1, 3) for b in (pred, gt) if len(b)] + [np.zeros((0, 3))])
  vertex_colors = np.repeat(np.asarray(colors, np.uint8).reshape(-1, 3), 8, axis=0)
  edges = [(8 * b + i, 8 * b + j) + tuple(colors[b]) for b in range(len(colors)) for i, j in BOX_EDGES]
  vertices = np.concatenate([corners, points])
  rgb = np.concatenate([vertex_colors, point_colors])
  with open(path, 'w') as f:
    f.write('ply\nformat ascii 1.0\n')
    for comment in comments:
      f.write(f'comment {comment}\n')
    f.write(f'element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n'
            'property uchar red\nproperty uchar green\nproperty uchar blue\n')
    f.write(f'element edge {len(edges)}\nproperty int vertex1\nproperty int vertex2\n'
            'property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n')
    for (x, y, z), (r, g, b) in zip(vertices, rgb):
      f.write(f'{x:.5f} {y:.5f} {z:.5f} {r} {g} {b}\n')
    for a, b, r, g, bl in edges:
      f.write(f'{a} {b} {r} {g} {bl}\n')
  return {'predictions': len(pred), 'ground_truth': len(gt), 'points': len(points), 'vertices': len(vertices),
          'edges': len(edges)}


# ----------------------------------------------------------------------------------------------- depth pictures

def colorize_depth(depth: np.ndarray, max_depth: float, valid: np.ndarray | None = None) -> np.ndarray:
  """Depth [H, W] metres -> [H, W, 3] uint8 RGB with OpenCV's turbo colour map over [0, max_depth] (near blue,
  far red); pixels with depth <= 0 or outside `valid` are black."""
  depth = np.asarray(depth, np.float64)
  scaled = np.clip(depth / max(float(max_depth), 1e-6), 0.0, 1.0)
  rgb = cv2.applyColorMap(np.round(scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
  missing = depth <= 0 if valid is None else (depth <= 0) | ~np.asarray(valid, bool)
  rgb[missing] = 0
  return rgb


def depth_scale_bar(height: int, max_depth: float, width: int = 64) -> np.ndarray:
  """A vertical colour bar for colorize_depth: max_depth at the top, 0 at the bottom, ticks labelled in metres.
  Returns [height, width, 3] uint8 RGB."""
  bar = np.zeros((height, width, 3), np.uint8)
  top, bottom, strip = 14, height - 6, 12
  span = max(bottom - top, 1)
  values = (bottom - np.arange(top, bottom + 1)) / span * max_depth
  column = colorize_depth(values[:, None] + 1e-9, max_depth)
  bar[top:bottom + 1, 4:4 + strip] = column
  step = _nice_step(max_depth, 4)
  for tick in np.arange(0.0, max_depth + 1e-9, step):
    row = int(round(bottom - tick / max_depth * span))
    cv2.line(bar, (4 + strip, row), (8 + strip, row), WHITE, 1)
    cv2.putText(bar, f'{tick:g}', (10 + strip, min(row + 4, height - 2)), _FONT, 0.32, WHITE, 1, cv2.LINE_AA)
  cv2.putText(bar, 'm', (4, 10), _FONT, 0.35, WHITE, 1, cv2.LINE_AA)
  return bar


def nice_max_depth(*depths: np.ndarray) -> float:
  """A round upper end for the depth colour map: the 99th percentile of the positive depths, rounded up to a
  multiple of 0.5 m (at least 0.5 m)."""
  positive = np.concatenate([np.asarray(d, np.float64).reshape(-1) for d in depths if d is not None])
  positive = positive[positive > 0]
  top = float(np.percentile(positive, 99)) if positive.size else 1.0
  return max(0.5, float(np.ceil(top * 2.0) / 2.0))


def nvs_comparison(pred_rgb: np.ndarray, gt_rgb: np.ndarray, pred_depth: np.ndarray,
                   gt_depth: np.ndarray | None = None, valid: np.ndarray | None = None, min_height: int = 240,
                   title: str = '') -> np.ndarray:
  """Side by side: rendered colour | ground truth | rendered depth [| ground-truth depth] | depth scale (metres).

  Args:
    pred_rgb, gt_rgb: [H, W, 3] floats in [0, 1] (or uint8).
    pred_depth: [H, W] metres; gt_depth: [H, W] metres (0 = missing) or None (panel left out when all missing).
    valid: [H, W] bool rays that enter the metrics (pixels outside are drawn black in the depth panel) or None.
    min_height: panels are upscaled by an integer factor (nearest) to at least this height.
    title: written in the header (e.g. scene, view, PSNR).

  Returns:
    [h, w, 3] uint8 RGB.
  """
  to_u8 = lambda x: x if np.asarray(x).dtype == np.uint8 else (np.clip(x, 0, 1) * 255).round().astype(np.uint8)
  have_gt_depth = gt_depth is not None and np.any(np.asarray(gt_depth) > 0)
  max_depth = nice_max_depth(pred_depth, gt_depth if have_gt_depth else None)
  panels = [('rendered', to_u8(pred_rgb)), ('ground truth', to_u8(gt_rgb)),
            ('rendered depth', colorize_depth(pred_depth, max_depth, valid))]
  if have_gt_depth:
    panels.append(('ground-truth depth', colorize_depth(gt_depth, max_depth)))
  factor = max(1, -(-int(min_height) // panels[0][1].shape[0]))
  header, gap = 34, 4
  scaled = [(name, cv2.resize(np.ascontiguousarray(p), None, fx=factor, fy=factor,
                              interpolation=cv2.INTER_NEAREST) if factor > 1 else p) for name, p in panels]
  height, width = scaled[0][1].shape[:2]
  bar = depth_scale_bar(height, max_depth)
  total_w = len(scaled) * (width + gap) + bar.shape[1]
  out = np.zeros((height + header, total_w, 3), np.uint8)
  for k, (name, panel) in enumerate(scaled):
    x = k * (width + gap)
    out[header:, x:x + width] = panel
    cv2.putText(out, name, (x + 4, header - 6), _FONT, 0.4, WHITE, 1, cv2.LINE_AA)
  out[header:, total_w - bar.shape[1]:] = bar
  cv2.putText(out, title, (4, 13), _FONT, 0.4, WHITE, 1, cv2.LINE_AA)
  return out
