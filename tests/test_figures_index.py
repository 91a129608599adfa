"""The figure index (figures/README.md) is remade from the runs' meta files and keeps hand-written notes."""

from __future__ import annotations

import json

from peeropt._cli.figures import write_index


def test_index_lists_runs_in_registry_order_and_keeps_notes(tmp_path):
    figures = {"b": ("experiments.b", "b_cfg", "Caption B."), "a": ("experiments.a", "a_cfg", "Caption A."),
               "missing": ("experiments.m", "m", "Never run.")}
    for name, secs in (("a", 12.4), ("b", 3.0)):
        meta = {"figure": f"{name}.png", "seconds": secs, "date": "2026-12-13", "commit": "abc1234",
                "key_numbers": {"value": 0.123456, "count": 3}}
        (tmp_path / f"{name}.meta.json").write_text(json.dumps(meta))
    (tmp_path / "a.notes.md").write_text("Written by hand.\n")
    text = write_index(tmp_path, figures).read_text()
    assert text.index("## b") < text.index("## a")
    assert "## missing" not in text
    assert "`experiments/a.py` with `configs/experiments/a_cfg.toml`; 12 s on 2026-12-13 at commit abc1234." in text
    section_a = text[text.index("## a"):]
    assert section_a.index("Written by hand.") < section_a.index("| value | 0.1235 |")
    assert "Written by hand." not in text[text.index("## b"):text.index("## a")]
