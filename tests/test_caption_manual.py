"""`tehor caption` stage, manual backend: typed fields, --from FILE, validation, --edit, caption.json schema."""

from __future__ import annotations

import json
import sys
import textwrap

import numpy as np
import pytest

from stages.base import MissingInput, UsageError
from stages.caption.prompts import PROMPT_VERSION
from stages.caption.stage import STAGE, CaptionParams, resolve_backend
from stages.core.body.vocabulary import PARTS
from stages.core.imageio import write_rgb


@pytest.fixture
def ctx(stage_ctx):
    write_rgb(stage_ctx.ws / "input.png", np.full((24, 32, 3), 0.5, np.float32))
    return stage_ctx


def _caption(ctx):
    return json.loads((ctx.out / "caption.json").read_text())


def test_manual_flags_write_caption_json(ctx):
    p = CaptionParams(backend="manual", object="Chair", description="a man sits on a chair",
                      contact="butt, left palm", relation_matcher="rules")
    res = STAGE.run(ctx, p)
    cap = _caption(ctx)
    assert res.backend == "manual"
    assert cap["object"] == "chair"
    assert cap["holistic"] == "a man sits on a chair."
    assert cap["contact"] == ["hips", "left hand"]
    assert cap["backend"] == "manual" and cap["model"] is None
    assert cap["prompt_version"] == PROMPT_VERSION
    assert set(cap["raw"]) >= {"holistic_answer", "contact_answer", "unmapped"}
    assert [r["relation"] for r in cap["relations"]] == ["sitting on"]
    assert cap["relations"][0]["subject"] == ["hips"]
    assert all(c in PARTS for c in cap["contact"])


def test_manual_none_contact_is_empty_list(ctx):
    STAGE.run(ctx, CaptionParams(object="ball", description="A man looks at a ball.", contact="none",
                                 relation_matcher="off"))
    cap = _caption(ctx)
    assert cap["contact"] == [] and cap["relations"] == []


def test_manual_unknown_part_is_a_usage_error_listing_the_vocabulary(ctx):
    with pytest.raises(UsageError) as e:
        STAGE.run(ctx, CaptionParams(object="ball", description="x", contact="left hand, tentacle"))
    msg = str(e.value)
    assert "'tentacle'" in msg and "right foot" in msg and "\n" not in msg


@pytest.mark.parametrize("kw, needle", [
    (dict(object="ball"), "description"),
    (dict(description="A man kicks a ball."), "object"),
    (dict(), "nothing to caption"),
])
def test_manual_missing_fields(ctx, kw, needle):
    with pytest.raises(UsageError, match=needle):
        STAGE.run(ctx, CaptionParams(backend="manual", **kw))


def test_from_json_and_yaml(ctx, tmp_path):
    js = tmp_path / "c.json"
    js.write_text(json.dumps({"object": "box", "description": "A man is seated on a small box.",
                              "contact": ["hips", "Right foot"]}))
    STAGE.run(ctx, CaptionParams(from_file=js, relation_matcher="rules"))
    assert _caption(ctx)["contact"] == ["hips", "right foot"]
    ym = tmp_path / "c.yaml"
    ym.write_text(textwrap.dedent("""\
        object: skateboard
        holistic: A boy rides a skateboard.
        contact: left foot, right foot
    """))
    STAGE.run(ctx, CaptionParams(from_file=ym, contact="none", relation_matcher="rules"))  # flags win
    cap = _caption(ctx)
    assert cap["object"] == "skateboard" and cap["contact"] == []
    assert cap["raw"]["source"] == str(ym)


def test_caption_json_can_be_fed_back(ctx, tmp_path):
    STAGE.run(ctx, CaptionParams(object="cup", description="A woman holds a cup.", contact="right hand",
                                 relation_matcher="rules"))
    back = tmp_path / "again.json"
    back.write_text((ctx.out / "caption.json").read_text())
    STAGE.run(ctx, CaptionParams(from_file=back, relation_matcher="rules"))
    assert _caption(ctx)["contact"] == ["right hand"]


@pytest.mark.parametrize("content, needle", [
    ("{not json", "not valid JSON"),
    ("[1, 2]", "expected a mapping"),
    ('{"object": "a", "description": "b", "colour": 1}', "unknown key"),
    ('{"object": "a", "description": "b", "contact": 5}', "contact must be"),
])
def test_from_file_errors(ctx, tmp_path, content, needle):
    f = tmp_path / "bad.json"
    f.write_text(content)
    with pytest.raises(UsageError, match=needle):
        STAGE.run(ctx, CaptionParams(from_file=f))


def test_missing_input_png(stage_ctx):
    with pytest.raises(MissingInput, match="input.png"):
        STAGE.run(stage_ctx, CaptionParams(object="a", description="b"))


def test_resolve_backend(tmp_path):
    assert resolve_backend(CaptionParams(object="x"), tmp_path) == "manual"
    assert resolve_backend(CaptionParams(model=str(tmp_path)), tmp_path) == "hf"
    assert resolve_backend(CaptionParams(model="gpt-4o"), tmp_path) == "openai"
    assert resolve_backend(CaptionParams(base_url="http://127.0.0.1:1/v1"), tmp_path) == "openai"
    assert resolve_backend(CaptionParams(), tmp_path) == "manual"
    with pytest.raises(UsageError, match="unknown"):
        resolve_backend(CaptionParams(backend="gpt"), tmp_path)


def _editor(tmp_path, body: str) -> str:
    script = tmp_path / "editor.py"
    script.write_text("import json, sys\np = sys.argv[1]\nd = json.load(open(p))\n" + body +
                      "\njson.dump(d, open(p, 'w'))\n")
    return f"{sys.executable} {script}"


def test_edit_revalidates_and_reparses_relations(ctx, tmp_path, monkeypatch):
    monkeypatch.delenv("VISUAL", raising=False)
    monkeypatch.setenv("EDITOR", _editor(tmp_path, "d['holistic'] = 'A man kicks the ball.'\n"
                                                   "d['contact'] = ['right foot']"))
    STAGE.run(ctx, CaptionParams(object="ball", description="A man stands.", contact="none", edit=True,
                                 relation_matcher="rules"))
    cap = _caption(ctx)
    assert cap["holistic"] == "A man kicks the ball." and cap["contact"] == ["right foot"]
    assert cap["raw"]["edited"] is True
    assert [r["relation"] for r in cap["relations"]] == ["kicking"]
    assert cap["relations"][0]["subject"] == ["right foot"]


def test_edit_with_bad_part_is_rejected(ctx, tmp_path, monkeypatch):
    monkeypatch.delenv("VISUAL", raising=False)
    monkeypatch.setenv("EDITOR", _editor(tmp_path, "d['contact'] = ['wing']"))
    with pytest.raises(UsageError, match="'wing'"):
        STAGE.run(ctx, CaptionParams(object="ball", description="A man.", edit=True, relation_matcher="off"))


def test_edit_without_editor(ctx, monkeypatch):
    monkeypatch.delenv("VISUAL", raising=False)
    monkeypatch.delenv("EDITOR", raising=False)
    with pytest.raises(UsageError, match="EDITOR"):
        STAGE.run(ctx, CaptionParams(object="ball", description="A man.", edit=True, relation_matcher="off"))
