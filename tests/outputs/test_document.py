"""The one document writer: the same blocks as Markdown and as a self-contained HTML page."""

import base64
import re

import numpy as np
import pytest

from sotif.outputs import document as doc

PNG = b"\x89PNG\r\n\x1a\nnot really"


def test_markdown_of_every_block():
    blocks = [doc.Heading("Title", 1), doc.Paragraph("two\nlines with `code`"), doc.Heading("Part"),
              doc.Bullets(["one", "two\nand more"]), doc.Table(["a", "b|c"], [["1", "x|y"]]),
              doc.Figure(PNG, "the plot", "the plot", "plot.png")]
    assert doc.markdown(blocks) == (
        "# Title\n\ntwo\nlines with `code`\n\n## Part\n\n- one\n- two\n  and more\n\n"
        "| a | b\\|c |\n|---|---|\n| 1 | x\\|y |\n\n![the plot](plot.png)\n")


def test_html_escapes_marks_code_and_embeds_figures():
    page = doc.html([doc.Heading("R&D <1>", 1), doc.Paragraph("see `a<b` & more"),
                     doc.Bullets(["x > y"]), doc.Table(["h"], [["<td>"]]),
                     doc.Figure(PNG, 'a "plot"', "its caption"), doc.Figure(PNG, "no caption")],
                    title="<t>")
    assert "<title>&lt;t&gt;</title>" in page and "<h1>R&amp;D &lt;1&gt;</h1>" in page
    assert "<p>see <code>a&lt;b</code> &amp; more</p>" in page and "<li>x &gt; y</li>" in page
    assert "<th>h</th>" in page and "<td>&lt;td&gt;</td>" in page
    sources = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
    assert [base64.b64decode(s) for s in sources] == [PNG, PNG]
    assert 'alt="a &quot;plot&quot;"' in page
    assert page.count("<figcaption>") == 1 and "<figcaption>its caption</figcaption>" in page


def test_a_markdown_figure_needs_a_file_to_link():
    with pytest.raises(ValueError, match="no file"):
        doc.markdown([doc.Figure(PNG, "embedded only")])


@pytest.mark.parametrize("value, kwargs, text", [
    (None, {}, "–"), (None, {"missing": "null"}, "null"), (0.12345, {}, "0.123"),
    (0.12345, {"digits": 4}, "0.1235"), (np.float64(2.0), {"digits": 0}, "2"), (3, {}, "3"),
    (True, {}, "True"), ("text", {}, "text"),
])
def test_format_value(value, kwargs, text):
    assert doc.format_value(value, **kwargs) == text
