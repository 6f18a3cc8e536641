"""Array [i, j, k] + ct_T_ijk <-> SimpleITK image, with an oblique geometry."""

from __future__ import annotations

import numpy as np

from app.pipeline.sitk_io import from_sitk, to_sitk
from app.pipeline.transforms import rotation_about_axis


def test_round_trip_keeps_values_and_geometry():
    rng = np.random.default_rng(1)
    arr = rng.integers(-1000, 1000, size=(7, 5, 4)).astype(np.int16)
    m = np.eye(4)
    m[:3, :3] = rotation_about_axis([1.0, 2.0, 3.0], 0.4) @ np.diag([0.7, 0.8, 1.5])
    m[:3, 3] = [-100.0, 20.5, 33.0]
    image = to_sitk(arr, m)
    assert image.GetSize() == (7, 5, 4)  # ITK sizes are (i, j, k)
    back, m2 = from_sitk(image)
    np.testing.assert_array_equal(back, arr)
    np.testing.assert_allclose(m2, m, atol=1e-9)
    # voxel (i, j, k) = (1, 2, 3) is where ITK puts index (1, 2, 3)
    p = image.TransformIndexToPhysicalPoint((1, 2, 3))
    np.testing.assert_allclose(p, m[:3, :3] @ [1, 2, 3] + m[:3, 3], atol=1e-9)
