"""docs/paper_map.md names code and tests that exist: every path in its table is a file or
folder of the repository, and every function, class or constant it names is defined."""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
IDENT = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)?$")


def _rows() -> list[list[str]]:
    lines = (REPO / "docs" / "paper_map.md").read_text().splitlines()
    rows = [[c.strip() for c in line.strip().strip("|").split("|")]
            for line in lines if line.startswith("| ") and not line.startswith("| paper")]
    assert len(rows) >= 20, "the table lost its rows"
    return rows


def _path_exists(token: str) -> bool:
    token = token.rstrip("/")
    if token.startswith("shared/") and not (REPO.parent / "shared").is_dir():
        return True  # a clone without the workspace's shared folder (CI): nothing to check
    if "/" not in token:  # a bare file name: somewhere in the package or the tests
        return any((REPO / "tests").rglob(token)) or any((REPO / "robotap").rglob(token))
    # `shared/...` is the workspace's shared folder beside the checkout.
    return any((base / token).exists()
               for base in (REPO / "robotap", REPO / "tests", REPO, REPO.parent))


def _defined(name: str, sources: str) -> bool:
    word = re.escape(name.split(".")[-1])
    return re.search(rf"(def |class ){word}\b|^\s*{word}\s*[:=]|\"{word}\"", sources, re.M) is not None


def test_every_path_and_name_in_the_paper_map_exists():
    sources = "\n".join(p.read_text() for p in (REPO / "robotap").rglob("*.py"))
    missing = []
    for row in _rows():
        for cell in row[2:4]:
            for token in re.findall(r"`([^`]+)`", cell):
                token = token.split(" (")[0]
                if token.endswith((".py", "/", ".toml")) or ("/" in token and " " not in token):
                    if not _path_exists(token):
                        missing.append(f"{row[0]}: path {token}")
                elif IDENT.match(token) and not _defined(token, sources):
                    missing.append(f"{row[0]}: name {token}")
    assert not missing, "\n".join(missing)
