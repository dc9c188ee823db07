"""tests/conftest.py's TEST_INDEX names every module of mmot_jax, and only test files that exist."""

from __future__ import annotations

from conftest import REPO, TEST_INDEX


def _modules() -> set[str]:
    out = set()
    for path in (REPO / "mmot_jax").rglob("*.py"):
        if path.name == "__init__.py":
            continue
        out.add(".".join(path.relative_to(REPO).with_suffix("").parts))
    return out


def test_every_module_is_indexed() -> None:
    modules = _modules()
    assert sorted(modules - set(TEST_INDEX)) == []
    assert sorted(set(TEST_INDEX) - modules) == []


def test_indexed_files_exist() -> None:
    missing = {m: f for m, files in TEST_INDEX.items() for f in files if not (REPO / "tests" / f).is_file()}
    assert missing == {}
