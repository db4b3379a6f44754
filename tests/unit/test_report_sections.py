"""``companion report supervision --only``: a section's rerun replaces that section of the page only."""

from __future__ import annotations

from companion.evaluate.report_supervision import merge_sections, section_names


def test_a_rerun_section_replaces_only_itself_and_new_ones_follow_the_order() -> None:
    names = section_names()
    assert names[0] == "fig7" and "sweep" in names
    # GIVEN a page with the core section and the sweep section, hand-written text between them
    page = merge_sections("", {"fig7": "## Fig. 7\nold core", "sweep": "## Sweep\nold sweep"})
    page = page.replace("<!-- /section:fig7 -->\n", "<!-- /section:fig7 -->\nkept by hand\n")
    # WHEN only the sweep is rebuilt, and a section the page lacks is added
    out = merge_sections(page, {"sweep": "## Sweep\nnew sweep", names[-1]: "## Last\nlast"})
    # THEN the core and the hand-written text are kept, the sweep replaced, the new section appended in order
    assert "old core" in out and "kept by hand" in out
    assert "new sweep" in out and "old sweep" not in out
    assert out.count("<!-- section:sweep -->") == 1
    assert out.index("<!-- section:fig7 -->") < out.index("<!-- section:sweep -->") < out.index("## Last")
