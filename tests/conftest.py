import jax
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drops jax's compiled programs after each test module. Every XLA CPU executable
    holds memory mappings of its own; the whole suite in one process compiled enough of
    them to reach the kernel's limit (vm.max_map_count, 65530 here: 11,568 mappings after
    tests/test_calibrate.py alone, 1,437 with this), and the next compilation crashed with
    a segmentation fault (twice, ~80% into the suite)."""
    yield
    jax.clear_caches()
