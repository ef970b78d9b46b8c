"""Writing sections of VALIDATION.md and BENCHMARKS.md, shared by the tools/ scripts."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_HEADERS = {
    "VALIDATION.md": "# Validation\n\nNumbers written by tools/validate_*.py.\n",
    "BENCHMARKS.md": "# Benchmarks\n\nNumbers written by tools/bench*.py.\n",
}


def write_section(name: str, body: str, file: str = "VALIDATION.md") -> None:
    """Replace (or append) the section ``## name`` of ``file`` (at the project root)."""
    path = ROOT / file
    text = path.read_text() if path.exists() else _HEADERS.get(file, f"# {path.stem}\n")
    head = f"## {name}\n"
    if head in text:
        before, rest = text.split(head, 1)
        after = rest[rest.find("\n## "):] if "\n## " in rest else ""
        text = before + head + body + after
    else:
        text = text.rstrip() + "\n\n" + head + body
    path.write_text(text.rstrip() + "\n")
