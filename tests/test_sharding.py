"""Labels sharded over several devices equal the one-device labels (CPU, 4 forced host devices)."""

import os
import subprocess
import sys

import pytest


@pytest.mark.timeout(480)
def test_sharded_labels_match_one_device():
    # XLA_FLAGS must be set before JAX starts, so the check runs in its own interpreter.
    script = os.path.join(os.path.dirname(__file__), "sharded_labels_check.py")
    result = subprocess.run([sys.executable, script], capture_output=True, text=True, timeout=450)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "identical" in result.stdout
