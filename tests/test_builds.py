"""The builds the tests compile (``tests/conftest.py``): the quick build unless a test is
marked ``optimised_build``, and a change of build compiles a function again."""

import jax
import jax.numpy as jnp
import pytest
from conftest import QUICK_BUILD
from jax._src import compiler

# one worker, in this order: the second test sees the first one's compile cleared
pytestmark = pytest.mark.xdist_group("builds")


def _overrides() -> dict:
    """The XLA debug options the next compile in this process is given."""
    options = compiler.get_compile_options(num_replicas=1, num_partitions=1)
    return dict(options.env_option_overrides)


@jax.jit
def _double(x):
    return 2.0 * x


def test_a_test_compiles_the_quick_build():
    assert _overrides() == QUICK_BUILD
    assert float(_double(jnp.float32(1.5))) == 3.0


@pytest.mark.optimised_build
def test_a_marked_test_compiles_the_optimised_build_and_compiles_again():
    assert not set(_overrides()) & set(QUICK_BUILD)
    # the caches were cleared at the change of build: the jitted function compiles again
    assert _double._cache_size() == 0
    assert float(_double(jnp.float32(1.5))) == 3.0 and _double._cache_size() == 1
