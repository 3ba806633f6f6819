"""What robots run stays light: the query side never imports the heavy packages."""

import json
import subprocess
import sys

from query_helpers import REPO

FORBIDDEN = ("sklearn", "scipy", "whyte.trainer", "whyte.store", "whyte.ingest", "matplotlib")


def test_query_peer_and_cli_import_only_numpy_msgpack_zenoh_cryptography():
    code = (
        "import sys, json; import whyte.query.peer, whyte.query.cli, whyte.query.questions, "
        "whyte.query.render, whyte.query.timeparse; "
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
    loaded = set(json.loads(done.stdout))
    assert not loaded & set(FORBIDDEN), loaded & set(FORBIDDEN)
    assert {"numpy", "msgpack", "zenoh", "cryptography"} <= loaded  # signatures: cryptography
