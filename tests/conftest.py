"""Test configuration shared by the whole suite.

* float64 is enabled so that tests can be parametrised over float32 and float64; the
  engine itself never relies on the global default: every array it makes has an explicit
  dtype taken from the state or the options.
* Strict dtype promotion (as in equinox/diffrax) turns accidental float32/float64 mixing
  into an error instead of a silent up-cast.
* XLA compiles at optimisation level 0 (compile time is most of the suite's time).
"""
import os

import tempfile  # noqa: E402

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The suite compiles a few hundred distinct steps and runs each briefly: XLA's CPU backend at
# optimisation level 0 compiles them ~1.5x faster (a shatter test with breakage: 129 -> 83 s
# on 2 cores) for slower code the tests hardly run.  The programs are the same; only the
# LLVM passes differ (set before JAX starts its backend; the commands the tests start inherit
# it).  Benchmarks and the command line keep XLA's default.
os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0")
# The suite (and the command lines it starts) caches pattern libraries and compiled steps in a
# folder of its own, never in the user's cache.
_CACHE = tempfile.mkdtemp(prefix="jaxbreak-test-cache-")
os.environ.setdefault("JAXBREAK_CACHE_DIR", os.path.join(_CACHE, "patterns"))
os.environ.setdefault("JAXBREAK_COMPILE_CACHE_DIR", os.path.join(_CACHE, "xla"))
# ... and leaves JAX's global persistent-cache setting alone when a test calls the CLI's main()
# in-process (tests of enable_compilation_cache itself clear this variable)
os.environ.setdefault("JAXBREAK_COMPILE_CACHE", "0")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture(params=["float32", "float64"])
def dtype(request):
    """Parametrise a test over both floating point precisions."""
    return request.param


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Free the compiled programs of each test module when it ends: a session of hundreds of
    compiled steps otherwise keeps all their JIT code mapped (tests share compiled functions
    within a module, rarely across modules)."""
    yield
    from jaxbreak.runner import clear_compiled

    clear_compiled()
    jax.clear_caches()
