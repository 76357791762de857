"""The suite's per-dtype tolerances, one table so that a tolerance is chosen, not invented.

* ``roundoff``: the same computation by two routes (jit vs eager, vmap vs a loop, a
  rearranged sum): a few ulps of the result, times a growth factor for long reductions.
* ``geometry``: a narrow-phase result against an independent construction (qhull, trimesh,
  brute force): the construction's own rounding of lengths of order 1.
* ``integration``: a trajectory against its closed form: O(dt²) errors of the schemes used.

Use as ``np.testing.assert_allclose(a, b, **TOL[dtype]["roundoff"])``.
"""
TOL = {
    "float64": {
        "roundoff": {"rtol": 1e-12, "atol": 1e-15},
        "geometry": {"rtol": 1e-9, "atol": 1e-9},
        "integration": {"rtol": 2e-3, "atol": 1e-9},
    },
    "float32": {
        "roundoff": {"rtol": 2e-5, "atol": 1e-6},
        "geometry": {"rtol": 1e-4, "atol": 1e-5},
        "integration": {"rtol": 5e-3, "atol": 1e-6},
    },
}


def tol(dtype: str, kind: str = "roundoff") -> dict:
    """``TOL[dtype][kind]`` (``dtype`` "float32" or "float64")."""
    return TOL[str(dtype)][kind]


def assert_same_forces(got, ref, dtype: str):
    """Two evaluations of one contact stage agree (``Forces`` of each): force, torque and
    compressive force to the geometry tolerance (absolute part scaled by the largest
    reference force), contact counts exactly."""
    import numpy as np

    t = tol(dtype, "geometry")
    scale = float(np.abs(np.asarray(ref.force)).max())
    for a, b in ((got.force, ref.force), (got.torque, ref.torque), (got.cf, ref.cf)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=t["rtol"], atol=t["rtol"] * scale)
    np.testing.assert_array_equal(np.asarray(got.n_contacts), np.asarray(ref.n_contacts))
