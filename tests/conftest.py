"""Shared pytest configuration for the Python suite."""

pytest_plugins = ("pytester",)  # the ehservo plugin's own tests run suites of their own


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "vm: boots a QEMU VM with a CAN-capable Debian kernel and vcan0 (ehservo.vcan_vm); "
        "about 5-10 s a test, deselect with -m 'not vm'")
