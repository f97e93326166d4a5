"""Just enough HTML parsing for the report tests: sections, tables, images, links."""

from __future__ import annotations

import dataclasses
from html.parser import HTMLParser


@dataclasses.dataclass
class Cell:
    text: str
    attrs: dict[str, str]


@dataclasses.dataclass
class Section:
    id: str
    text: str = ""
    tables: list[list[list[Cell]]] = dataclasses.field(default_factory=list)
    images: list[str] = dataclasses.field(default_factory=list)
    classes: list[str] = dataclasses.field(default_factory=list)


class _Parser(HTMLParser):
    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.sections: dict[str, Section] = {}
        self.links: list[str] = []
        self.current: Section | None = None
        self.cell: Cell | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = {k: v or "" for k, v in attrs}
        if tag == "section":
            self.current = self.sections.setdefault(a["id"], Section(a["id"]))
        if tag == "a" and "href" in a:
            self.links.append(a["href"])
        if self.current is None:
            return
        if "class" in a:
            self.current.classes.append(a["class"])
        if tag == "table":
            self.current.tables.append([])
        elif tag == "tr":
            self.current.tables[-1].append([])
        elif tag in ("td", "th"):
            self.cell = Cell("", a)
            self.current.tables[-1][-1].append(self.cell)
        elif tag == "img":
            self.current.images.append(a["src"])

    def handle_endtag(self, tag: str) -> None:
        if tag == "section":
            self.current = None
        elif tag in ("td", "th"):
            self.cell = None

    def handle_data(self, data: str) -> None:
        if self.cell is not None:
            self.cell.text += data
        if self.current is not None:
            self.current.text += data


def parse(text: str) -> tuple[dict[str, Section], list[str]]:
    """``({section id: Section}, every href)`` of a report page."""
    p = _Parser()
    p.feed(text)
    p.close()
    return p.sections, p.links
