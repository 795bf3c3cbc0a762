"""``uscenes_tools.rotations`` computes what scipy's ``Rotation`` and ``Slerp`` compute, bit for
bit against the scipy the formulas were taken from (the poses a build stores did not change
when the build stopped using scipy), to rounding against any other scipy, and a build does not
import ``scipy.spatial``."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import scipy
from scipy.spatial.transform import Rotation, Slerp

from uscenes_tools.rotations import QuaternionSlerp, matrix_to_quat, quat_to_matrix

# The scipy whose operations ``rotations`` repeats; another may order them otherwise.
SCIPY_TRANSCRIBED = "1.17."


def assert_same(ours: np.ndarray, scipys: np.ndarray) -> None:
    if scipy.__version__.startswith(SCIPY_TRANSCRIBED):
        assert np.array_equal(ours, scipys)
    else:
        np.testing.assert_allclose(ours, scipys, rtol=0, atol=1e-14)


RNG = np.random.default_rng(7)
RAW_QUATS = RNG.normal(size=(3000, 4))  # not unit: both normalise on the way in


def test_quat_to_matrix_is_scipys_bit_for_bit() -> None:
    assert_same(quat_to_matrix(RAW_QUATS), Rotation.from_quat(RAW_QUATS).as_matrix())
    for q in RAW_QUATS[:50]:  # one at a time, as make_transform calls it
        assert_same(quat_to_matrix(q), Rotation.from_quat(q).as_matrix())


def test_matrix_to_quat_is_scipys_bit_for_bit() -> None:
    matrices = Rotation.from_quat(RAW_QUATS).as_matrix()
    chained = matrices @ matrices[::-1] @ matrices  # a TF chain's product, orthogonal to rounding
    for m in (matrices, chained):
        assert_same(matrix_to_quat(m), Rotation.from_matrix(m).as_quat())
    every_branch = [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    for m in every_branch:
        assert_same(matrix_to_quat(m), Rotation.from_matrix(m).as_quat())


def test_a_matrix_off_orthogonal_goes_the_way_scipy_takes() -> None:
    m = Rotation.from_quat(RAW_QUATS[0]).as_matrix() + 1e-7
    assert_same(matrix_to_quat(m), Rotation.from_matrix(m).as_quat())


@pytest.mark.parametrize("steps", ["random", "smooth"])
def test_slerp_is_scipys_bit_for_bit(steps: str) -> None:
    n = 400
    times = np.cumsum(RNG.integers(1_000_000, 60_000_000, n)).astype(np.float64)
    drift = np.cumsum(RNG.normal(scale=0.01, size=(n, 4)), axis=0) + np.array([0.0, 0.0, 0.0, 1.0])
    quats = RAW_QUATS[:n] if steps == "random" else drift
    query = np.sort(RNG.uniform(times[0], times[-1], 3000))
    query[:3] = times[:3]  # exactly on samples, the first included
    query[-1] = times[-1]
    expected = Slerp(times, Rotation.from_quat(quats))(query).as_matrix()
    assert_same(QuaternionSlerp(times, quats).matrices(query), expected)


def test_slerp_refuses_what_it_cannot_interpolate() -> None:
    with pytest.raises(ValueError, match="increasing"):
        QuaternionSlerp(np.array([0.0, 0.0]), RAW_QUATS[:2])
    with pytest.raises(ValueError, match="must lie in"):
        QuaternionSlerp(np.array([0.0, 1.0]), RAW_QUATS[:2]).matrices(np.array([2.0]))


def test_a_build_does_not_import_scipy_spatial() -> None:
    code = "import sys, uscenes_tools.build; print('scipy.spatial' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
