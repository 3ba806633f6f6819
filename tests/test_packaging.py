"""whyte installs as one `whyte` package: nothing else at the top of site-packages."""

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
IGNORED = (".git", ".venv", "build", "*.egg-info", "__pycache__", "var", ".*_cache")


def build_wheel(out: Path) -> Path:
    # Built from a copy: setuptools leaves a build/ folder beside the sources it builds.
    source = out.parent / "source"
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(*IGNORED))
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(out), str(source)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (wheel,) = out.glob("whyte-*.whl")
    return wheel


def test_wheel_holds_only_the_whyte_package_and_imports_beside_decoy_folders(tmp_path):
    wheel = build_wheel(tmp_path / "dist")
    with zipfile.ZipFile(wheel) as archive:
        names = archive.namelist()
        top_level = next(n for n in names if n.endswith("top_level.txt"))
        assert archive.read(top_level).decode().split() == ["whyte"]
    assert {n.split("/")[0] for n in names} == {"whyte", wheel.name.split("-py3")[0] + ".dist-info"}
    for module in ("formats/wire.py", "store/engine.py", "trainer/fit.py", "core/keys.py"):
        assert f"whyte/{module}" in names, module

    site = tmp_path / "site"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--target",
            str(site),
            str(wheel),
        ],
        check=True,
        capture_output=True,
        timeout=300,
    )
    # Folders named like the old top-level packages in the user's directory change nothing.
    work = tmp_path / "work"
    for decoy in ("store", "trainer", "query", "ingest"):
        (work / decoy).mkdir(parents=True)
        (work / decoy / "__init__.py").write_text("raise ImportError('decoy imported')\n")
    code = (
        f"import sys; sys.path.insert(0, {str(site)!r}); "
        "import whyte, whyte.trainer.fit, whyte.store.engine, whyte.query.peer, whyte.formats.wire;"
        " "
        "print(whyte.__file__, whyte.trainer.fit.__file__)"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=work, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert all(path.startswith(str(site)) for path in done.stdout.split()), done.stdout


def test_the_editable_install_maps_every_package_to_its_folder():
    code = (
        "import whyte, whyte.ingest, whyte.store, whyte.trainer, whyte.query; "
        "print(*(m.__file__ for m in (whyte, whyte.ingest, whyte.store, whyte.trainer, "
        "whyte.query)))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd="/", capture_output=True, text=True, check=True
    )
    folders = [Path(p).parent.relative_to(ROOT).as_posix() for p in done.stdout.split()]
    assert folders == ["whyte", "ingest", "store", "trainer", "query"]
