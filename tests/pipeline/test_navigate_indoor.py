"""Table 3 with several indoor styles (a column each and a pooled one) and the learned methods' window
cell (``--model-cell``: 0.25 m for the indoor models)."""

from __future__ import annotations

from pipeline import methods as M
from pipeline.episodes import make_episode
from pipeline.navigate import INDOOR_ALL, NavigateConfig, aggregate, markdown
from sim import city as C
from tests.conftest import ROOT


def _row(method, style, outcome):
    return {
        "method": method,
        "style": style,
        "altitude": 0.5,
        "outcome": outcome,
        "map_l1_m": 0.1,
        "prior_l1_m": 0.2,
    }


def test_indoor_styles_get_columns_and_a_pooled_one():
    eps = [_row("prior", "indoor_office", "success"), _row("prior", "indoor_office", "collision")]
    eps += [_row("prior", "indoor_hall", "success")] * 3
    rows = aggregate(eps, ["prior"])
    pooled = next(r for r in rows if r["style"] == INDOOR_ALL)
    assert (pooled["episodes"], pooled["success"]) == (5, 4)
    md = markdown(rows, ["prior"], ["indoor_office", "indoor_hall"])
    assert "| indoor_office 0.5 m | indoor_hall 0.5 m | indoor all 0.5 m |" in md
    assert "| prior | - | 50% (n=2) | 100% (n=3) | 80% (n=5) |" in md
    # one indoor style: no pooled row, the old column name for ``indoor``
    rows = aggregate([_row("prior", "indoor", "success")], ["prior"])
    assert not any(r["style"] == INDOOR_ALL for r in rows)
    assert "indoor 0.5 m" in markdown(rows, ["prior"], ["indoor"])


def test_model_cell_reaches_the_learned_method():
    assert NavigateConfig(styles=["indoor_hall"], model_cell=0.25).model_cell == 0.25
    m = M.make_method("vgf_rgb", model=ROOT / "models" / "vgfnet_lite.onnx", cell=0.25)
    city = C.generate("indoor_hall", 9000)
    m.reset(make_episode(city, 0, 0.5, disturb_share=0.3))
    assert m.fuser.params.window.cell == 0.25 and m.fuser.params.window.size == 20
