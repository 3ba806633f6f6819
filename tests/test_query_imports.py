"""What robots run stays light: the query side never imports the heavy packages."""

import json
import subprocess
import sys

from query_helpers import REPO

FORBIDDEN = {"sklearn", "scipy", "whyte.trainer", "whyte.store", "whyte.ingest", "matplotlib"}


def loaded_after_importing(*modules: str) -> set[str]:
    """Top-level and two-level module names (``numpy``, ``whyte.trainer``) loaded by a fresh
    interpreter that imports `modules`."""
    code = (
        f"import sys, json; import {', '.join(modules)}; "
        "print(json.dumps(sorted({'.'.join(m.split('.')[:2]) for m in sys.modules} "
        "| {m.split('.')[0] for m in sys.modules})))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    return set(json.loads(done.stdout))


def test_query_model_and_snapshot_import_only_numpy_and_msgpack():
    loaded = loaded_after_importing("whyte.query.model", "whyte.query.snapshot")
    assert not loaded & FORBIDDEN, loaded & FORBIDDEN
    assert {"numpy", "msgpack"} <= loaded


def test_query_peer_and_cli_import_only_numpy_msgpack_zenoh_cryptography():
    loaded = loaded_after_importing(
        "whyte.query.peer",
        "whyte.query.cli",
        "whyte.query.questions",
        "whyte.query.render",
        "whyte.core.timeparse",
    )
    assert not loaded & FORBIDDEN, loaded & FORBIDDEN
    assert {"numpy", "msgpack", "zenoh", "cryptography"} <= loaded  # signatures: cryptography
