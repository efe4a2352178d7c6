"""Suite-wide: which tests are `slow` (real processes, MuJoCo episodes, training runs, installs).

`make test-fast` (pytest -m "not slow") is the inner loop; `make test` and CI run everything. A test
is slow when its module is listed here, when it starts processes through the `procs` fixture, or
when it runs a documentation block against a real kf-serve."""

import pytest

SLOW_MODULES = {
    "tests/client/test_e2e.py", "tests/client/test_eval.py", "tests/client/test_failover.py",
    "tests/client/test_rerun_e2e.py", "tests/client/test_light_install.py", "tests/client/test_rerun_mode.py",
    "tests/server/test_secure_links.py", "tests/server/test_rerun_telemetry.py", "tests/server/test_fuzz.py",
    "tests/server/test_openpi.py", "tests/server/test_reload.py", "tests/server/test_concurrency.py",
    "tests/envs/test_registry.py", "tests/envs/test_dexart.py", "tests/envs/test_metaworld.py",
    "tests/envs/test_adroit.py", "tests/envs/test_collect.py", "tests/envs/test_camera.py",
    "tests/policy/test_train.py", "tests/policy/test_train_speed.py", "tests/policy/test_bundled_checkpoint.py",
}


def pytest_collection_modifyitems(config, items):
    slow = pytest.mark.slow
    for item in items:
        path = item.nodeid.split("::", 1)[0]
        if (path in SLOW_MODULES or "procs" in getattr(item, "fixturenames", ())
                or item.nodeid.startswith("tests/test_docs.py::test_python_block_runs")):
            item.add_marker(slow)
