"""docs/layout.md and the README's architecture part describe the tree as it is."""

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("whyte", "core", "formats", "query", "ingest", "store", "trainer", "ros", "deploy")


def modules_in_tree() -> set[str]:
    found = set()
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            relative = path.relative_to(ROOT).as_posix()
            if path.name == "__main__.py" or (path.name == "__init__.py" and package != "whyte"):
                continue
            found.add(relative)
    return found


def test_layout_lists_every_module_once_and_nothing_else():
    text = (ROOT / "docs" / "layout.md").read_text()
    listed = re.findall(r"^- `([\w/]+\.py)`: \S", text, re.M)
    assert len(listed) == len(set(listed)), "a module is listed twice"
    tree = modules_in_tree()
    assert not tree - set(listed), (
        f"modules missing from docs/layout.md: {sorted(tree - set(listed))}"
    )
    assert not set(listed) - tree, (
        f"docs/layout.md lists absent modules: {sorted(set(listed) - tree)}"
    )


def test_readme_architecture_names_only_modules_that_exist():
    readme = (ROOT / "README.md").read_text()
    part = readme.split("## Architecture", 1)[1].split("\n## ", 1)[0]
    rooms = "|".join(PACKAGES)
    named = set(re.findall(rf"`((?:{rooms})/[\w/]+\.py)`", part))
    assert named, "the architecture part names no module"
    assert not named - modules_in_tree(), sorted(named - modules_in_tree())
    for folder in [f"{room}/" for room in PACKAGES]:
        assert f"`{folder}`" in part, folder


# The rooms in dependency order: a room imports only rooms before it.
ROOMS = ("core", "formats", "query", "ingest", "store", "trainer", "deploy")
# ROS codecs import nothing of whyte, so any room may read bags or rmw_zenoh keys with them;
# the other ROS modules are adapters on top of query and ingest, reached only from CLIs.
ROS_CODECS = {"whyte.ros.bags", "whyte.ros.fieldpath", "whyte.ros.rmw"}
WHYTE_MODULES = {
    ".".join(["whyte", *path.relative_to(ROOT).with_suffix("").parts]).removesuffix(".__init__")
    for room in (*ROOMS, "ros")
    for path in (ROOT / room).rglob("*.py")
}


def _whyte_imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # `from whyte.ros import bags` imports the module whyte.ros.bags
            for alias in node.names:
                full = f"{node.module}.{alias.name}"
                found.add(full if full in WHYTE_MODULES else node.module)
    return {name for name in found if name.startswith("whyte.")}


def _room_violations(path: Path) -> list[str]:
    room = path.relative_to(ROOT).parts[0]
    wrong = []
    for name in sorted(_whyte_imports(path)):
        other = name.split(".")[1]
        if other == room or name in ROS_CODECS:
            continue
        if room == "ros":
            allowed = other in ("core", "formats", "query", "ingest") and path.stem not in {
                "bags",
                "fieldpath",
                "rmw",
            }
        elif other == "ros":
            allowed = path.name == "cli.py"
        else:
            allowed = other in ROOMS and ROOMS.index(other) < ROOMS.index(room)
        if not allowed:
            wrong.append(f"{path.relative_to(ROOT)} imports {name}")
    return wrong


def test_rooms_import_only_the_rooms_before_them():
    wrong = []
    for room in (*ROOMS, "ros"):
        for path in sorted((ROOT / room).rglob("*.py")):
            wrong += _room_violations(path)
    assert not wrong, "\n".join(wrong)


def test_the_store_imports_no_ingest_module():
    found = [
        f"{path.relative_to(ROOT)}: {name}"
        for path in (ROOT / "store").rglob("*.py")
        for name in _whyte_imports(path)
        if name.startswith("whyte.ingest")
    ]
    assert not found, found


def test_no_private_name_is_imported_across_modules():
    found = []
    for path in sorted(ROOT.rglob("*.py")):
        if ".venv" in path.parts or "build" in path.parts:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("whyte"):
                found += [
                    f"{path.relative_to(ROOT)}: {node.module}.{alias.name}"
                    for alias in node.names
                    if alias.name.startswith("_")
                ]
    assert not found, found
