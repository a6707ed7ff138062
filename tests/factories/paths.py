"""Where the repository and its bundled examples are, for tests at any depth of the tree."""

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = REPO_ROOT / "examples"
