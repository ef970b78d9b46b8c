"""Writing sections of VALIDATION.md, shared by the tools/validate_*.py scripts."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def write_section(name: str, body: str) -> None:
    """Replace (or append) the section ``## name`` of VALIDATION.md."""
    path = ROOT / "VALIDATION.md"
    text = (path.read_text() if path.exists()
            else "# Validation\n\nNumbers written by tools/validate_*.py.\n")
    head = f"## {name}\n"
    if head in text:
        before, rest = text.split(head, 1)
        after = rest[rest.find("\n## "):] if "\n## " in rest else ""
        text = before + head + body + after
    else:
        text = text.rstrip() + "\n\n" + head + body
    path.write_text(text.rstrip() + "\n")
