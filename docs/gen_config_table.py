"""Write the config key table of docs/config.md from `jaxapic.app.config.describe()`.

    python docs/gen_config_table.py           rewrite the table between the markers in place
    python docs/gen_config_table.py --check   exit 1, changing nothing, if the table is stale

The table is plain Markdown between two comment lines, so `mkdocs build` needs no plugin for it;
tests/test_docs.py checks that it equals `describe()`, and `make docs` runs this script first.
"""

import sys
from pathlib import Path

PAGE = Path(__file__).with_name("config.md")
BEGIN = "<!-- BEGIN config table: python docs/gen_config_table.py writes it from describe() -->"
END = "<!-- END config table -->"


def table_in(text: str) -> str:
    """The Markdown between the markers of `text` (stripped); ValueError without both markers."""
    start, end = text.find(BEGIN), text.find(END)
    if start < 0 or end < start:
        raise ValueError(f"the page needs the lines {BEGIN!r} and, after it, {END!r}")
    return text[start + len(BEGIN):end].strip()


def with_table(text: str, table: str) -> str:
    """`text` with the Markdown between its markers replaced by `table`."""
    table_in(text)  # both markers present
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n\n{table.strip()}\n\n{END}{tail}"


def main(argv: list[str]) -> int:
    from jaxapic.app.config import describe

    text = PAGE.read_text()
    new = with_table(text, describe())
    if "--check" in argv:
        if new != text:
            print(f"{PAGE}: the config table is stale; run python docs/gen_config_table.py")
            return 1
        return 0
    if new != text:
        PAGE.write_text(new)
        print(f"{PAGE}: config table rewritten")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
