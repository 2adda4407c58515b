import jax
import pytest

# Implicit rank promotion hides shape bugs: make it an error in the test run (as in Kidger's suites).
# x64 stays off, as for users; float64 tests enable it locally with the `x64` fixture.
jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield
