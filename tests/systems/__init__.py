"""Test-local systems: plugins that live only in the test suite and register with ``flatres.plugins.register``."""
