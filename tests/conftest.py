"""Test configuration shared by the whole suite.

* float64 is enabled so that tests can be parametrised over float32 and float64; the
  engine itself never relies on the global default: every array it makes has an explicit
  dtype taken from the state or the options.
* Strict dtype promotion (as in equinox/diffrax) turns accidental float32/float64 mixing
  into an error instead of a silent up-cast.
"""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture(params=["float32", "float64"])
def dtype(request):
    """Parametrise a test over both floating point precisions."""
    return request.param
