import os

# jax's persistent compilation cache, shared by the pytest-xdist workers and the CLI
# subprocesses the tests start (they read the same environment). Most of the suite's time
# is XLA compilation (tests/test_container.py: ~75 s of its 140 s), and many tests compile
# the same programs again: the same step of the same scene in another module (after the
# fixture below drops the in-memory programs) or in a `jaxdem` subprocess. A fresh clone
# starts with an empty cache, so CI still compiles everything once. Set
# JAX_COMPILATION_CACHE_DIR yourself to put it elsewhere.
_CACHE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".pytest_cache", "jax-compilation")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.normpath(_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

# The longest modules first (pytest-xdist's `--dist loadfile` hands modules to the workers
# in collection order), so that the two workers finish together: the modules of about a
# minute or more here, longest first, then the rest in file order, which keeps the end of
# the run short (longest processing time first). Ranked by the module totals
# of the 80 longest tests of a CI run on a fresh clone (`--durations=80`, 2026-12-24,
# pytest 931 s); the order before it, measured 2026-12-18, lacked
# test_calibrate_flow_rule.py (110 s by then). test_collision.py (many short tests, none
# among the 80) keeps its place after test_gradients.py.
LONGEST_FIRST = ("test_chute.py", "test_hard_cases.py", "test_steady_chute.py", "test_engine.py",
                 "test_calibrate.py", "test_calibrate_flow_rule.py", "test_container.py", "test_discharge.py",
                 "test_gradients.py", "test_collision.py", "test_io.py", "test_readme.py", "test_flow_rule.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order kept otherwise


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drops jax's compiled programs after each test module. Every XLA CPU executable
    holds memory mappings of its own; the whole suite in one process compiled enough of
    them to reach the kernel's limit (vm.max_map_count, 65530 here: 11,568 mappings after
    tests/test_calibrate.py alone, 1,437 with this), and the next compilation crashed with
    a segmentation fault (twice, ~80% into the suite)."""
    yield
    jax.clear_caches()
