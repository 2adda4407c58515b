import jax
import pytest

# Implicit rank promotion hides shape bugs: make it an error in the test run (as in Kidger's suites).
# x64 stays off, as for users; float64 tests enable it locally with the `x64` fixture.
jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


@pytest.fixture(autouse=True, scope="module")
def release_compiled_programs():
    """Drop JAX's compiled programs after each module. XLA:CPU maps memory for every kernel of every
    program it keeps, and the suite in one process (without `-n`) reached the kernel's limit of 65,530
    maps (`vm.max_map_count`) in `test_gradient_contract.py`, where XLA aborted."""
    yield
    jax.clear_caches()
