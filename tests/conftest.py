"""Shared pytest configuration for the Python suite."""


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "vm: boots a QEMU VM with a CAN-capable Debian kernel and vcan0 (tools/vcan_vm.py); "
        "about 5-10 s a test, deselect with -m 'not vm'")
