"""docs/layout.md and the README's architecture part describe the tree as it is."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("whyte", "query", "ingest", "store", "trainer")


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
    named = set(re.findall(r"`((?:whyte|query|ingest|store|trainer)/[\w/]+\.py)`", part))
    assert named, "the architecture part names no module"
    assert not named - modules_in_tree(), sorted(named - modules_in_tree())
    for folder in ("query/core/", "query/fleet/", "whyte/"):
        assert f"`{folder}`" in part, folder
