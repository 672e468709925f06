"""Box drawing: corners, near-plane clipping before projection, image clipping, pixels actually drawn."""

import numpy as np
import pytest

from nerfdet_jax import visualize

# A camera at the world origin looking down +z (world2cam = identity), 100 x 80 image.
K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]])
HW = (80, 100)


def _project(point):
  return point[0] / point[2] * K[0, 0] + K[0, 2], point[1] / point[2] * K[1, 1] + K[1, 2]


def _distance_to_segment(points, a, b):
  a, b = np.asarray(a, float), np.asarray(b, float)
  t = np.clip(((points - a) @ (b - a)) / max((b - a) @ (b - a), 1e-12), 0, 1)
  return np.linalg.norm(points - (a + t[:, None] * (b - a)), axis=-1)


def test_box_corners_closed_form_and_yaw():
  corners = visualize.box_corners(np.array([[1.0, 2.0, 3.0, 2.0, 4.0, 6.0]]))[0]
  assert corners.shape == (8, 3)
  np.testing.assert_allclose(corners.min(0), [0, 0, 0])
  np.testing.assert_allclose(corners.max(0), [2, 4, 6])
  np.testing.assert_allclose(corners[0], [0, 0, 0])
  np.testing.assert_allclose(corners[5], [2, 0, 6])        # bit 2 -> x, bit 1 -> y, bit 0 -> z
  assert len(visualize.BOX_EDGES) == 12
  for a, b in visualize.BOX_EDGES:
    assert np.count_nonzero(corners[a] != corners[b]) == 1
  turned = visualize.box_corners(np.array([[0.0, 0.0, 0.0, 2.0, 4.0, 6.0, np.pi / 2]]))[0]
  np.testing.assert_allclose(turned.max(0), [2, 1, 3], atol=1e-12)     # a quarter turn swaps the x / y extents


def test_a_known_corner_pixel_is_drawn():
  box = np.array([0.1, -0.05, 3.0, 0.6, 0.5, 1.0])
  corner = box[:3] - box[3:] / 2                            # (-0.2, -0.3, 2.5): in front, inside the image
  u, v = _project(corner)
  u, v = int(round(u)), int(round(v))
  assert (u, v) == (42, 28)
  image = np.full(HW + (3,), 7, np.uint8)
  drawn = visualize.draw_boxes(image, box[None], np.array([3]), np.eye(4), K)
  np.testing.assert_array_equal(drawn[v, u], visualize.PALETTE[3])
  assert np.all(image == 7)                                 # the input is not modified
  assert np.all(drawn[0, 0] == 7) and np.all(drawn[79, 99] == 7)
  edges = visualize.project_box_edges(box, np.eye(4), K, HW)
  assert len(edges) == 12
  # Every drawn pixel lies on one of the projected edges.
  changed = np.argwhere(np.any(drawn != 7, axis=-1))[:, ::-1].astype(float)
  distance = np.min([_distance_to_segment(changed, a, b) for a, b in edges], axis=0)
  assert distance.max() <= 1.0
  custom = visualize.draw_boxes(image, box[None], np.array([0]), np.eye(4), K, colors=[(1, 2, 3)], thickness=2)
  np.testing.assert_array_equal(custom[v, u], [1, 2, 3])


def test_a_box_behind_the_camera_draws_nothing():
  box = np.array([0.0, 0.0, -3.0, 1.0, 1.0, 1.0])
  assert visualize.project_box_edges(box, np.eye(4), K, HW) == []
  image = np.zeros(HW + (3,), np.uint8)
  np.testing.assert_array_equal(visualize.draw_boxes(image, box[None], np.array([0]), np.eye(4), K), image)
  # A world2cam that turns the camera around brings it into view.
  turn = np.diag([-1.0, 1.0, -1.0, 1.0])
  assert len(visualize.project_box_edges(box, turn, K, HW)) == 12


def test_a_box_straddling_the_near_plane_draws_only_its_visible_part():
  # z from -1 to 3: the 4 far-face edges are whole, the 4 depth edges are cut at the near plane (and then by the
  # image border), the near face (z = -1) is behind the camera.
  box = np.array([0.0, 0.0, 1.0, 0.4, 0.4, 4.0])
  edges = visualize.project_box_edges(box, np.eye(4), K, HW, near=0.05)
  assert len(edges) == 8
  far = [(_project((sx * 0.2, sy * 0.2, 3.0))) for sx in (-1, 1) for sy in (-1, 1)]
  expected = []
  for sx in (-1, 1):
    for sy in (-1, 1):
      # Along a depth edge u - 50 = 20 sx / z and v - 40 = 20 sy / z: the image border v = 0 or 79 comes first.
      z = 20 / 39 if sy > 0 else 20 / 40
      border = (50 + sx * 20 / z, 40 + sy * 20 / z)
      expected.append((_project((sx * 0.2, sy * 0.2, 3.0)), border))
  for start, end in expected:
    assert any(np.allclose(sorted([a, b]), sorted([start, end]), atol=1e-6) for a, b in edges), (start, end)
  for a, b in edges:
    for u, v in (a, b):
      assert 0 <= u <= 99 and 0 <= v <= 79
  for i, corner in enumerate(far):
    assert sum(np.allclose(p, corner) for e in edges for p in e) == 3, i   # 2 face edges + 1 depth edge
  image = np.zeros(HW + (3,), np.uint8)
  drawn = visualize.draw_boxes(image, box[None], np.array([1]), np.eye(4), K)
  changed = np.argwhere(np.any(drawn != 0, axis=-1))[:, ::-1].astype(float)
  distance = np.min([_distance_to_segment(changed, a, b) for a, b in edges], axis=0)
  assert distance.max() <= 1.0
  # Projecting the z = -1 corners without clipping would draw the square (30, 20)-(70, 60): its edge midpoints
  # are far from every true edge and stay blank.
  for u, v in ((50, 20), (50, 60), (30, 40), (70, 40)):
    assert not drawn[v - 1:v + 2, u - 1:u + 2].any(), (u, v)
  for start, end in expected:
    mid = np.round((np.asarray(start) + np.asarray(end)) / 2).astype(int)
    assert drawn[mid[1], mid[0]].any()


def test_labels_and_scores_write_text():
  box = np.array([[0.0, 0.0, 3.0, 0.8, 0.8, 0.8]])
  image = np.zeros((120, 160, 3), np.uint8)
  k = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])
  plain = visualize.draw_boxes(image, box, np.array([2]), np.eye(4), k)
  named = visualize.draw_boxes(image, box, np.array([2]), np.eye(4), k, class_names=['a', 'b', 'chair'],
                               scores=np.array([0.87]))
  assert np.count_nonzero(named.any(-1)) > np.count_nonzero(plain.any(-1)) + 20
  with pytest.raises(IndexError):
    visualize.draw_boxes(image, box, np.array([5]), np.eye(4), k, class_names=['a'])
