"""Tests of ilvm_jax.geometry.boxes and types.Boxes: rotated IoU and separating-axis overlap
against the shapely oracle (tests.helpers), hand values, and the jax variants against numpy."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely
from hypothesis import given, settings, strategies as st

from ilvm_jax import geometry
from ilvm_jax.types import Boxes, ValidationError
from tests.helpers import shapely_iou, shapely_polygons

_iou32 = jax.jit(geometry.box_iou)
_iou32_matrix = jax.jit(geometry.box_iou_matrix)
_overlap32 = jax.jit(geometry.boxes_overlap)


def _random_boxes(rng, n, spread=3.0):
  """(n, 5) BOX_COLUMNS boxes: centres in [-spread, spread]^2, any heading, 0.3-6 m sides."""
  return np.concatenate([rng.uniform(-spread, spread, (n, 2)), rng.uniform(-4, 4, (n, 1)),
                         rng.uniform(0.3, 6, (n, 2))], -1)


def _pair(u):
  """Two boxes from 10 uniforms in [0, 1]: a anywhere within 30 m of the origin, b within
  3 m of it (so that most pairs overlap)."""
  a = np.array([u[0] * 60 - 30, u[1] * 60 - 30, (u[4] - 0.5) * 2 * np.pi, 0.5 + 6 * u[2],
                0.5 + 3 * u[3]])
  b = np.array([a[0] + (u[5] - 0.5) * 6, a[1] + (u[6] - 0.5) * 6, (u[9] - 0.5) * 2 * np.pi,
                0.5 + 6 * u[7], 0.5 + 3 * u[8]])
  return a, b


# --------------------------------------------------------------------------- IoU


def test_box_iou_matches_shapely_on_random_boxes():
  rng = np.random.default_rng(1)
  a, b = _random_boxes(rng, 3000), _random_boxes(rng, 3000)
  b[:50] = a[:50]  # coincident
  b[50:100] = a[50:100]
  b[50:100, 2] += math.pi  # same box, flipped heading
  b[100:150] = a[100:150]
  b[100:150, 0] += a[100:150, 3]  # touching ends (x-aligned only when yaw = 0: just shifted)
  ref = shapely_iou(a, b)
  assert 0.2 < np.mean(ref > 0) < 0.95  # a mix of overlapping and disjoint pairs
  got = geometry.box_iou(a, b)
  assert got.dtype == np.float64
  np.testing.assert_allclose(got, ref, atol=1e-9)
  np.testing.assert_allclose(got[:100], 1.0, atol=1e-12)
  # float32 jax under jit.
  j = _iou32(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32))
  assert j.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(j), ref, atol=2e-5)


def test_box_iou_hand_values_and_broadcast():
  a = np.array([0.0, 0.0, 0.0, 4.0, 2.0])
  shifted = np.array([2.0, 0.0, 0.0, 4.0, 2.0])  # half overlap: 4 / (8 + 8 - 4) = 1/3
  square = np.array([0.0, 0.0, 0.0, 2.0, 2.0])
  square_rot = np.array([0.0, 0.0, math.pi / 4, 2.0, 2.0])  # octagon 8(sqrt2 - 1)
  far = np.array([10.0, 0.0, 0.3, 4.0, 2.0])
  touch = np.array([4.0, 0.0, 0.0, 4.0, 2.0])
  oct_area = 8 * (math.sqrt(2) - 1)
  cases = [(a, a, 1.0), (a, shifted, 1 / 3), (square, square_rot, oct_area / (8 - oct_area)),
           (a, far, 0.0), (a, touch, 0.0), (a, np.array([0.0, 0.0, math.pi / 2, 4.0, 2.0]), 4 / 12)]
  for x, y, want in cases:
    assert float(shapely_iou(x, y)) == pytest.approx(want, abs=1e-9)
    assert float(geometry.box_iou(x, y)) == pytest.approx(want, abs=1e-9)
    assert float(_iou32(jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32))) == \
        pytest.approx(want, abs=1e-6)
  m = geometry.box_iou_matrix(np.stack([a, far]), np.stack([a, shifted, far]))
  assert m.shape == (2, 3)
  np.testing.assert_allclose(m, [[1, 1 / 3, 0], [0, 0, 1]], atol=1e-9)
  np.testing.assert_allclose(geometry.box_iou(np.stack([a, far])[:, None], a), m[:, :1])
  # Batched matrices: (B, N, 5) x (B, M, 5) -> (B, N, M).
  batch = geometry.box_iou_matrix(np.stack([np.stack([a, far])] * 3), np.stack([a[None]] * 3))
  assert batch.shape == (3, 2, 1)


def test_box_iou_float32_matrix_matches_shapely():
  rng = np.random.default_rng(0)
  a = _random_boxes(rng, 40, 4.0)
  b = _random_boxes(rng, 30, 4.0)
  b[:5] = a[:5] + np.array([0.3, -0.2, 0.4, 0.0, 0.0])  # plenty of heavy overlaps
  b[5:8] = a[5:8] * np.array([1, 1, 0, 1, 1]) + np.array([0, 0, math.pi / 2, 0, 0])
  got = np.asarray(_iou32_matrix(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)))
  want = shapely_iou(a[:, None], b[None])
  assert (want > 0.05).sum() > 30  # the test exercises real overlaps
  np.testing.assert_allclose(got, want, atol=1e-5)
  np.testing.assert_allclose(geometry.box_iou_matrix(a, b), want, atol=1e-9)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.floats(0, 1), min_size=10, max_size=10))
def test_box_iou_matches_shapely_hypothesis(u):
  """Property: numpy float64 to 1e-9 and jitted float32 to 1e-5 of the shapely IoU, up to
  30 m from the origin; symmetric."""
  a, b = _pair(u)
  want = float(shapely_iou(a, b))
  assert abs(float(geometry.box_iou(a, b)) - want) < 1e-9
  assert abs(float(geometry.box_iou(b, a)) - want) < 1e-9
  got32 = float(_iou32(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)))
  assert abs(got32 - want) < 1e-5


def test_box_iou_symmetric_identity_far_and_touching():
  rng = np.random.default_rng(1)
  a = jnp.asarray(_random_boxes(rng, 25, 3.0), jnp.float32)
  m = np.asarray(_iou32_matrix(a, a))
  np.testing.assert_allclose(m, m.T, atol=1e-6)
  np.testing.assert_allclose(np.diag(m), 1.0, atol=1e-5)
  far = a.at[:, 0].add(100.0)
  np.testing.assert_array_equal(np.asarray(_iou32_matrix(a, far)), 0.0)
  # Far from the origin (float32 accuracy), identical and edge-touching boxes.
  bus = jnp.array([[60.0, -35.0, 0.7, 12.0, 2.5]])
  np.testing.assert_allclose(np.asarray(_iou32_matrix(bus, bus)), [[1.0]], atol=1e-5)
  # Same-heading boxes end to end (collinear edges), rotated and far out: IoU 0.
  heading = np.array([np.cos(0.7), np.sin(0.7)], np.float32)
  nose = bus.at[0, :2].add(jnp.asarray(12.0 * heading))
  np.testing.assert_allclose(np.asarray(_iou32_matrix(bus, nose)), [[0.0]], atol=1e-6)
  np.testing.assert_allclose(geometry.box_iou_matrix(np.asarray(bus, np.float64),
                                                     np.asarray(nose, np.float64)), 0.0,
                             atol=1e-9)


def test_box_iou_gradient_is_finite_on_degenerate_pairs():
  """The detector's IoU loss differentiates box_iou: identical, touching and disjoint pairs
  (masked crossings, parallel edges) give finite gradients."""
  a = jnp.array([[0.0, 0.0, 0.0, 4.0, 2.0]] * 3)
  b = jnp.array([[0.0, 0.0, 0.0, 4.0, 2.0], [4.0, 0.0, 0.0, 4.0, 2.0], [9.0, 0.0, 0.3, 4.0, 2.0]])
  g = jax.jit(jax.grad(lambda x, y: jnp.sum(geometry.box_iou(x, y)), argnums=(0, 1)))(a, b)
  assert all(bool(jnp.all(jnp.isfinite(x))) for x in g)


# --------------------------------------------------------------------------- overlap


@settings(max_examples=80, deadline=None)
@given(st.lists(st.floats(0, 1), min_size=10, max_size=10))
def test_boxes_overlap_and_gap_match_shapely_hypothesis(u):
  """Property: the separating-axis test says overlap exactly when shapely's polygons
  intersect (away from touching), and a positive gap is a lower bound of their distance."""
  a, b = _pair(u)
  pa, pb = shapely_polygons(a), shapely_polygons(b)
  dist = float(shapely.distance(pa, pb))
  gap = float(geometry.separating_gap(*geometry.unpack_boxes(a), *geometry.unpack_boxes(b)))
  assert gap <= dist + 1e-9
  if dist > 1e-6 or float(shapely.area(shapely.intersection(pa, pb))) > 1e-6:
    assert bool(geometry.boxes_overlap(a, b)) == bool(shapely.intersects(pa, pb))
    assert bool(_overlap32(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32))) == \
        bool(shapely.intersects(pa, pb))



def test_boxes_overlap_random_and_touching():
  rng = np.random.default_rng(3)
  a, b = _random_boxes(rng, 3000), _random_boxes(rng, 3000)
  touch = a.copy()
  touch[:, :2] += a[:, 3:4] * np.stack([np.cos(a[:, 2]), np.sin(a[:, 2])], -1)
  inter = shapely.intersects(shapely_polygons(a), shapely_polygons(b))
  ov = geometry.boxes_overlap(a, b)
  assert 0.2 < ov.mean() < 0.9
  np.testing.assert_array_equal(ov, inter)
  assert geometry.boxes_overlap(a, touch).all()  # touching counts as overlap
  np.testing.assert_allclose(geometry.box_iou(a, touch), 0.0, atol=1e-9)  # ... at IoU 0


# --------------------------------------------------------------------------- jnp == numpy


def test_jax_variants_equal_numpy():
  """One implementation for both array modules: jax float32 results equal the numpy
  float64 ones up to float32 rounding (overlap: except pairs touching within rounding)."""
  rng = np.random.default_rng(0)
  a = np.concatenate([rng.uniform(-4, 4, (2000, 2)), rng.uniform(-3, 3, (2000, 1)),
                      rng.uniform(1, 5, (2000, 2))], -1)
  b = np.concatenate([rng.uniform(-4, 4, (2000, 2)), rng.uniform(-3, 3, (2000, 1)),
                      rng.uniform(1, 5, (2000, 2))], -1)
  a32, b32 = jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
  want = geometry.boxes_overlap(a, b)
  got = np.asarray(_overlap32(a32, b32))
  assert 0.2 < want.mean() < 0.8  # both outcomes are exercised
  assert (got == want).mean() > 0.998  # float32 vs float64 only differs at touching pairs
  np.testing.assert_allclose(np.asarray(_iou32(a32, b32)), geometry.box_iou(a, b), atol=2e-5)
  gap = lambda x, y: geometry.separating_gap(*geometry.unpack_boxes(x), *geometry.unpack_boxes(y))
  np.testing.assert_allclose(np.asarray(jax.jit(gap)(a32, b32)), gap(a, b), atol=1e-5)
  np.testing.assert_allclose(np.asarray(geometry.box_corners(*geometry.unpack_boxes(a32))),
                             geometry.box_corners(*geometry.unpack_boxes(a)), atol=1e-5)
  # Mixed inputs go to jax.
  assert isinstance(geometry.box_iou(a32, b), jax.Array)
  assert isinstance(geometry.pack_boxes(a[:, :2], a32[:, 2], a[:, 3], a[:, 4]), jax.Array)


# --------------------------------------------------------------------------- packing, Boxes


def test_box_corners_counter_clockwise_from_front_left():
  c = geometry.box_corners(np.array([1.0, 2.0]), np.array(math.pi / 2), np.array(4.0),
                           np.array(2.0))
  np.testing.assert_allclose(c, [[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]], atol=1e-12)
  x, y = c[:, 0], c[:, 1]
  assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) == pytest.approx(8.0)


def test_pack_unpack_round_trip_and_broadcast():
  assert geometry.BOX_COLUMNS == ("x_m", "y_m", "yaw_rad", "length_m", "width_m")
  xy = np.arange(12.0).reshape(3, 2, 2)
  p = geometry.pack_boxes(xy, np.zeros((3, 2)), 4.5, np.array([2.0, 1.8]))
  assert p.shape == (3, 2, 5) and p.dtype == np.float64
  out = geometry.unpack_boxes(p)
  np.testing.assert_array_equal(out[0], xy)
  np.testing.assert_array_equal(out[2], 4.5)
  np.testing.assert_array_equal(out[3], np.broadcast_to([2.0, 1.8], (3, 2)))


def test_boxes_dataclass_packs_jits_and_validates():
  rng = np.random.default_rng(0)
  packed = _random_boxes(rng, 6).reshape(2, 3, 5).astype(np.float32)
  valid = np.array([[True, True, False], [True, False, False]])
  boxes = Boxes.from_packed(packed, valid).validate()
  np.testing.assert_array_equal(boxes.packed(), packed)
  # A pytree: through jit, the packed form comes back as a jax array.
  out = jax.jit(lambda b: b.replace(xy_m=b.xy_m + 1.0).packed())(boxes)
  np.testing.assert_allclose(np.asarray(out[..., :2]), packed[..., :2] + 1.0)
  np.testing.assert_array_equal(np.asarray(out[..., 2:]), packed[..., 2:])
  # Padding may hold anything; valid boxes may not.
  bad = packed.copy()
  bad[0, 2] = np.nan
  Boxes.from_packed(bad, valid).validate()
  bad[0, 1, 3] = 0.0
  with pytest.raises(ValidationError, match="boxes.length_m.*non-positive"):
    Boxes.from_packed(bad, valid).validate("scene 3")
  bad[0, 1, 0] = np.inf
  with pytest.raises(ValidationError, match="boxes.xy_m.*non-finite"):
    Boxes.from_packed(bad, valid).validate()
  with pytest.raises(ValidationError, match="boxes.yaw_rad.*shape"):
    Boxes(packed[..., :2], packed[:1, :, 2], packed[..., 3], packed[..., 4], valid).validate()
  with pytest.raises(ValidationError, match="boxes.valid.*dtype"):
    Boxes.from_packed(packed, valid.astype(np.int32)).validate()
