"""Shared fixtures. `stack`: the processes of one bus test (tests/bus_stack.py); a test
module may set ``STACK_SETTINGS = {section: {key: value}}`` to change its whyte.toml."""

import pytest
from bus_stack import Stack


@pytest.fixture
def stack(request, tmp_path):
    s = Stack(tmp_path, **getattr(request.module, "STACK_SETTINGS", {}))
    yield s
    s.close()
