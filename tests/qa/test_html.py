"""The self-contained HTML helpers, checked in headless Chromium."""

from __future__ import annotations

import re

import numpy as np

from uscenes_tools.config import GridConfig
from uscenes_tools.qa import figures, html
from uscenes_tools.qa.browser import check_page


def _page(png: bytes) -> str:
    body = html.section("s1", "Section <one>", "what to look for",
                        html.figure(png, "a <b>caption</b>", "heatmap & more")
                        + html.table(["a", "b"], [[1, "<x>"]], numeric=[True], row_ids=["frame-s-1"]))
    return html.page("QA test", "meta", [("s1", "Section")], body)


def test_page_is_self_contained_and_escaped():
    grid = GridConfig()
    png = figures.heatmaps({"occupied": np.random.default_rng(0).random(grid.shape)}, grid, None, "t")
    text = _page(png)
    assert png.startswith(b"\x89PNG")
    assert "Section &lt;one&gt;" in text and "&lt;x&gt;" in text and 'alt="heatmap &amp; more"' in text
    # Nothing is fetched: the only URLs are data: URIs and in-page anchors.
    assert not re.search(r'(src|href)="(?!data:|#)', text)
    assert "<script" not in text


def test_page_renders_in_chromium_without_broken_images(tmp_path, chromium):
    png = figures.histograms([("x", np.arange(10.0), "ms", [(3.0, "limit")])])
    path = tmp_path / "page.html"
    path.write_text(_page(png))
    seen = check_page(path, chromium=chromium)
    assert seen.title == "QA test"
    assert seen.num_images == 1 and seen.broken_images == ()
    assert seen.screenshot_png.startswith(b"\x89PNG")

    broken = tmp_path / "broken.html"
    broken.write_text(_page(png).replace(html.data_uri(png), "data:image/png;base64,AAAA"))
    assert check_page(broken, chromium=chromium).broken_images == ("heatmap & more",)
