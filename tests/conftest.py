"""Shared pytest configuration for the Python suite."""

pytest_plugins = ("pytester",)  # the ehservo plugin's own tests run suites of their own


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "vm: boots a QEMU VM with a CAN-capable Debian kernel and vcan0 (ehservo.vcan_vm); "
        "about 5-10 s a test, deselect with -m 'not vm'")
    config.addinivalue_line(
        "markers",
        "alone: changes what every test reads (a file of the checkout), so it must not run beside another test; "
        "make test runs these, and the vm tests, after the rest has run on pytest-xdist's workers")


def pytest_runtest_setup(item):
    import os

    import pytest

    # On a pytest-xdist worker another test runs at the same time: a vm test's emulated rig falls behind
    # under the load, an alone test's edit is read by the other worker (make test runs both in a pass of their own).
    if os.environ.get("PYTEST_XDIST_WORKER") and ({"vm", "alone"} & {m.name for m in item.iter_markers()}):
        pytest.skip("runs alone, not on a pytest-xdist worker: pytest -m 'vm or alone' without -n")
