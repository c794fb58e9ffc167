"""The README's API snippet runs as written (the docstring examples run as doctests with
``make test``)."""

import re
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"


def test_readme_python_snippets_run():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "no python snippet in the README"
    for code in blocks:
        exec(compile(code, "README.md", "exec"), {})
