import os
import shutil
import tempfile

import jax
import pytest

# Implicit rank promotion hides shape bugs: make it an error in the test run (as in Kidger's suites).
# x64 stays off, as for users; float64 tests enable it locally with the `x64` fixture.
jax.config.update("jax_numpy_rank_promotion", "raise")


def _compilation_cache(run: str) -> str:
    return os.path.join(tempfile.gettempdir(), f"jaxraster-test-compilations-{run}")


# The workers of a `pytest -n` run share a compilation cache of their own: a program that both compile
# (the suite's time is mostly XLA's compile time) is compiled once. The controller removes it at the end.
if "PYTEST_XDIST_TESTRUNUID" in os.environ:
    jax.config.update("jax_compilation_cache_dir", _compilation_cache(os.environ["PYTEST_XDIST_TESTRUNUID"]))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)

_CACHES = set()


@pytest.hookimpl(optionalhook=True)
def pytest_configure_node(node):
    """xdist, in the controller: the cache of this run's workers."""
    _CACHES.add(_compilation_cache(node.workerinput["testrunuid"]))


def pytest_unconfigure(config):
    for cache in _CACHES:
        shutil.rmtree(cache, ignore_errors=True)


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield
